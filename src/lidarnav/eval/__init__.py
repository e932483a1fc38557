"""Closed-loop evaluation: scenarios, the loop, metrics, reports."""
