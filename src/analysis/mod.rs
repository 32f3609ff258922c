//! Kernels of the Python analyses: the few loops over particle pairs that numpy cannot do
//! without quadratic memory.

pub mod pairs;
