//! The settings of the essential-matrix and homography LO-RANSACs (their sample loop is
//! [`crate::sampling::sample_loop`], shared with PnP).

use crate::sampling::SampleBudget;

/// Settings of one LO-RANSAC run (either model).
pub struct RansacSettings {
    pub th2: f64,
    /// Scale² of the Cauchy loss of the final refinement.
    pub cauchy2: f64,
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    pub seed: u64,
    pub refine: bool,
}

impl RansacSettings {
    /// The sample loop's part of the settings.
    pub fn budget(&self) -> SampleBudget {
        SampleBudget {
            confidence: self.confidence,
            min_iterations: self.min_iterations,
            max_iterations: self.max_iterations,
            seed: self.seed,
        }
    }
}
