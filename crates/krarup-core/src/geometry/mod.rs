//! Rotations and camera models with analytic Jacobians.

mod frame;
mod rotation;

pub use frame::{FrameCamera, Projection};
pub use rotation::{opk_matrix, opk_matrix_derivatives, Mat3};
