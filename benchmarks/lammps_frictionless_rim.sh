#!/bin/sh
# --launcher for benchmarks/lammps_engine.py: the deck's rim fix without friction (gamma_t = 0,
# mu = 0: the rim of the reference deck of docs/physics.md 4.4, fix addforce without friction),
# then LAMMPS on one rank. siloflow runs it in the run directory as: LAUNCHER lmp -in in.silo ...
awk '$1 == "fix" && $2 == "rim" { $9 = 0; $10 = 0 } { print }' in.silo > in.silo.tmp && mv in.silo.tmp in.silo
exec mpirun -np 1 "$@"
