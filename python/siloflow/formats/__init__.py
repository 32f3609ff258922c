"""File formats: H5MD (native), LAMMPS text dumps, VTK."""
