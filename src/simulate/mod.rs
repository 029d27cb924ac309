//! Simulated organ masks and breathing sequences with known ground truth.

pub mod shapes;
