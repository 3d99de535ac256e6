"""Depth methods the paper compares against, run after the same structure from small motion."""
