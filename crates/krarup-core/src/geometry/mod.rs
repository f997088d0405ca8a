//! Rotations and camera models with analytic Jacobians.

mod bal;
mod frame;
mod rotation;

pub use bal::{angle_axis_matrix, bal_centre, bal_project, bal_project_with_jacobians, BalParams};

pub use frame::{FrameCamera, Projection};
pub use rotation::{opk_matrix, opk_matrix_derivatives, Mat3};
