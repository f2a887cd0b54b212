"""Labelled indoor RGB-D scans that the project renders itself."""
