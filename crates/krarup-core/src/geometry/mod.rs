//! Rotations and camera models with analytic Jacobians.

mod bal;
mod calibration;
mod colmap;
mod frame;
mod rotation;

pub use bal::{
    bal_centre, bal_project, bal_project_rotated, bal_project_rotated_with_jacobians,
    bal_project_with_jacobians, BalParams,
};
pub use calibration::{CalibratedProjection, Calibration, PARAMETERS, PARAMETER_NAMES};
pub use colmap::{
    angle_axis_to_quaternion, quaternion_matrix, quaternion_to_angle_axis, CameraModel, Intrinsics,
    MAX_INTRINSICS,
};
pub use frame::{FrameCamera, Projection};
pub use rotation::{
    angle_axis_matrix, opk_matrix, opk_matrix_derivatives, rotate_angle_axis_with_jacobian,
    AngleAxisRotation, Mat3, OpkRotation,
};
