//! The photogrammetric block: parameter blocks (images, cameras, points) and observation groups.

mod intersection;

pub use intersection::forward_intersection;

use crate::geometry::{Calibration, FrameCamera};

/// Index of a camera in [`Block::cameras`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CameraId(pub u32);
/// Index of an image in [`Block::images`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ImageId(pub u32);
/// Index of an object point in [`Block::points`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PointId(pub u32);

/// A camera with its identifier.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Identifier from the input.
    pub name: String,
    /// The interior orientation without distortion (c, x0, y0 of `calibration`).
    pub model: FrameCamera,
    /// Interior orientation and additional parameters (adjusted on output when estimated).
    pub calibration: Calibration,
    /// The parameters to estimate (self-calibration), ascending.
    pub estimate: Vec<Estimated>,
}

/// A camera parameter to estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimated {
    /// Index into [`crate::geometry::PARAMETER_NAMES`].
    pub index: usize,
    /// A priori sigma: the input value becomes a weighted observation; `None`: free.
    pub sigma: Option<f64>,
}

/// An image with its exterior orientation.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Identifier from the input.
    pub name: String,
    /// The camera that took it.
    pub camera: CameraId,
    /// X0, Y0, Z0 (object units), omega, phi, kappa (radians).
    pub orientation: [f64; 6],
    /// Whether the orientation is held fixed.
    pub fixed: bool,
}

/// An object point.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Identifier from the input.
    pub name: String,
    /// Coordinates (approximate on input, adjusted on output).
    pub xyz: [f64; 3],
}

/// The image coordinates of one object point in one image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageObservation {
    /// The image.
    pub image: ImageId,
    /// The object point.
    pub point: PointId,
    /// Observed x, y (image units).
    pub xy: [f64; 2],
    /// A priori sigma of one coordinate (image units).
    pub sigma: f64,
}

/// A ground control point (or check point).
#[derive(Debug, Clone, PartialEq)]
pub struct ControlPoint {
    /// The object point.
    pub point: PointId,
    /// Given X, Y, Z.
    pub xyz: [f64; 3],
    /// Sigma of X and Y; `None` when the planimetry is not observed.
    pub sigma_xy: Option<f64>,
    /// Sigma of Z; `None` when the height is not observed.
    pub sigma_z: Option<f64>,
    /// A check point: compared, not used.
    pub check: bool,
}

/// An observed projection centre (GNSS): X0, Y0, Z0 of one image, one group of three
/// components.
#[derive(Debug, Clone, PartialEq)]
pub struct GnssCentre {
    /// The image.
    pub image: ImageId,
    /// Observed X0, Y0, Z0.
    pub xyz: [f64; 3],
    /// A priori sigma of each component (object units).
    pub sigma: f64,
}

/// A block of images ready to adjust.
#[derive(Debug, Clone, PartialEq)]
pub struct Block {
    /// Cameras.
    pub cameras: Vec<Camera>,
    /// Images.
    pub images: Vec<Image>,
    /// Object points.
    pub points: Vec<Point>,
    /// Image observations.
    pub observations: Vec<ImageObservation>,
    /// Control and check points.
    pub control: Vec<ControlPoint>,
    /// Observed projection centres (GNSS).
    pub gnss: Vec<GnssCentre>,
    /// A priori sigma of unit weight (the image-coordinate sigma).
    pub sigma_ref: f64,
    /// Flying height (object units), when given.
    pub flying_height: Option<f64>,
}

/// Why a block cannot be adjusted as it is.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BlockError {
    /// Too little control (and too few fixed images) to define the datum.
    #[error("the block has no datum: {0}")]
    NoDatum(String),
    /// An object point that neither rays nor control determine.
    #[error("point '{point}' is observed in {rays} image(s) and has no control: it cannot be determined")]
    Undetermined {
        /// Identifier of the point.
        point: String,
        /// Its image observations.
        rays: usize,
    },
    /// A structure-from-motion point that only one image observes.
    #[error("point {0} is observed in one image only: nothing fixes its depth")]
    SingleRay(String),
    /// The options are not valid.
    #[error("invalid options: {0}")]
    Options(String),
    /// A one-ray point without complete control coordinates and without points.csv entry.
    #[error("point '{0}' is observed in one image only and has no complete approximate coordinates: give them in points.csv (or full control)")]
    NoApproximation(String),
    /// Forward intersection found no position.
    #[error("point '{0}' has no approximate coordinates and its rays do not intersect")]
    NoIntersection(String),
}

impl Block {
    /// Image observations per object point.
    pub fn rays(&self) -> Vec<usize> {
        let mut rays = vec![0; self.points.len()];
        for o in &self.observations {
            rays[o.point.0 as usize] += 1;
        }
        rays
    }

    /// Check that every point is determined and that the block has a datum.
    pub fn check_geometry(&self) -> Result<(), BlockError> {
        self.check_geometry_with(true)
    }

    /// Check that every point is determined, and with `datum` that the block has a datum.
    pub fn check_geometry_with(&self, datum: bool) -> Result<(), BlockError> {
        let rays = self.rays();
        let mut has_xy = vec![false; self.points.len()];
        let mut has_z = vec![false; self.points.len()];
        let (mut n_xy, mut n_z) = (0, 0);
        // A free network does not use the control: only rays determine the points.
        for c in self.control.iter().filter(|c| !c.check && datum) {
            let i = c.point.0 as usize;
            if rays[i] == 0 {
                continue;
            }
            if c.sigma_xy.is_some() {
                has_xy[i] = true;
                n_xy += 1;
            }
            if c.sigma_z.is_some() {
                has_z[i] = true;
                n_z += 1;
            }
        }
        for (i, p) in self.points.iter().enumerate() {
            let determined = rays[i] >= 2
                || (rays[i] == 1 && (has_xy[i] || has_z[i]))
                || (has_xy[i] && has_z[i]);
            if !determined && rays[i] > 0 {
                return Err(BlockError::Undetermined {
                    point: p.name.clone(),
                    rays: rays[i],
                });
            }
        }
        if !datum {
            return Ok(());
        }
        // An observed projection centre fixes the datum like a 3D control point.
        n_xy += self.gnss.len();
        n_z += self.gnss.len();
        let fixed = self.images.iter().filter(|im| im.fixed).count();
        let ok = fixed >= 2 || (fixed == 1 && (n_xy >= 1 || n_z >= 1)) || (n_xy >= 2 && n_z >= 3);
        if !ok {
            return Err(BlockError::NoDatum(format!(
                "{n_xy} planimetric and {n_z} height control point(s) and {fixed} fixed image(s); \
                 a block needs at least 2 planimetric and 3 height control points (or fixed images, or observed projection centres), or datum = \"free\" under [adjustment]"
            )));
        }
        Ok(())
    }
}
