"""Headless matplotlib figures of episodes and experiments."""
