"""Datasets: the DDD17/DDD20 format (reader, writer), sim recordings, the GEFU protocol, the training cache."""
