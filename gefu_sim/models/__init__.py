"""GEFU@1, GEFU@2 and PilotNet networks, training profiles, checkpoints and training."""
