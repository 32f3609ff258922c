"""Bridges to other codes: a DEM scenario as a LAMMPS deck that computes the same forces."""
