//! Configuration of the descriptor stage.

use serde::{Deserialize, Serialize};

/// Settings of [`super::DescriptorSolver`]. The descriptors themselves have no
/// free parameters in the paper; only the degeneracy test is tunable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DescribeConfig {
    /// A face is degenerate (zero area) when twice its area is at most this
    /// fraction of the sum of its squared edge (triangle) or diagonal (quad)
    /// lengths. Scale-free; 1e-10 flags only numerically collapsed faces.
    pub degenerate_tolerance: f64,
}

impl Default for DescribeConfig {
    fn default() -> Self {
        DescribeConfig {
            degenerate_tolerance: 1e-10,
        }
    }
}
