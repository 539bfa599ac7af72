"""Figures, tables and viewers for run outputs (`fltp viz ...`). Reads files only: no torch, no models."""
