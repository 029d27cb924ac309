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

impl DescribeConfig {
    /// Checks the tolerance (keys without the `describe.` prefix); the solver
    /// also runs this before each frame.
    pub fn validate(&self) -> Result<(), crate::bounds::BadValue> {
        crate::bounds::number(
            "degenerate_tolerance",
            self.degenerate_tolerance,
            std::ops::Bound::Included(0.0),
            std::ops::Bound::Excluded(1.0),
            "2 x face area / sum of squared edges at which a face is degenerate",
        )
    }
}
