"""Metrics, open-loop and closed-loop runners, reports and plots."""
