"""Fitting: photometric 3DGS (fit-rgb) and the language field (fit-lang)."""
