//! Evaluation against ground truth: the project's yardstick for every result of the method.
//!
//! [`metrics`] holds the scores (Hungarian clustering accuracy, NMI, IoU, weak-label recall, map
//! accuracy, route cost ratio) on plain arrays; [`ground_truth`] wraps the simulator's `gt/`
//! folder reader; [`report`] scores the service's outputs section by section into one [`Report`].

pub mod ground_truth;
pub mod metrics;
pub mod report;

pub use ground_truth::{GreyImage, Truth, TruthError};
pub use report::{Assignment, MaskSource, Report, RouteAnswer};
