"""The record of a run for people: telemetry and frames while it runs, an HTML report after.

Reads run folders and writes pictures; it never drives the cell.
"""
