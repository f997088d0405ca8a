//! COLMAP models on the generic Schur model: each image's pose is six unknowns, angle-axis w
//! (from COLMAP's quaternion) and t, with P = R(w) X + t; the intrinsics of each camera are
//! shared by its images, held fixed or (option `intrinsics`) estimated as shared parameters.

use super::outcome::{Outcome, Scene};
use super::schur::{Projector, SchurModel, SchurProblem, SharedJacobian, SharedLayout, StepRule};
use crate::geometry::{
    angle_axis_matrix, angle_axis_to_quaternion, quaternion_to_angle_axis, AngleAxisRotation,
    CameraModel, Intrinsics,
};
use crate::io::ColmapModel;
use crate::problem::BlockError;
use crate::robust::{run_schedule, IntrinsicsChoice, Options, TraceEntry};
use crate::Error;
use std::ops::ControlFlow;

/// The COLMAP camera models; pose parameters [w (angle-axis), t].
pub struct ColmapProjector {
    /// Model and intrinsics of each image's camera.
    cameras: Vec<(CameraModel, Intrinsics)>,
    /// The camera of each image (index into `cameras`).
    camera_of_image: Vec<usize>,
    /// The free intrinsics of each camera (indices into its parameters).
    layout: SharedLayout,
    /// COLMAP's camera ids, for names.
    ids: Vec<u32>,
}

impl ColmapProjector {
    /// The projector of a model whose every image names one of its cameras.
    pub fn new(model: &ColmapModel, choice: IntrinsicsChoice) -> Result<Self, String> {
        let index = model.camera_index();
        let camera_of_image = model
            .images
            .iter()
            .map(|im| {
                index.get(&im.camera_id).copied().ok_or_else(|| {
                    format!(
                        "image '{}' names camera {}, which the model does not have",
                        im.name, im.camera_id
                    )
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let free = model
            .cameras
            .iter()
            .map(|c| {
                let names = c.model.param_names();
                (0..names.len())
                    .filter(|&k| match choice {
                        IntrinsicsChoice::None => false,
                        IntrinsicsChoice::All => true,
                        IntrinsicsChoice::FocalAndDistortion => !names[k].starts_with('c'),
                    })
                    .collect()
            })
            .collect();
        Ok(ColmapProjector {
            cameras: model
                .cameras
                .iter()
                .map(|c| (c.model, c.intrinsics()))
                .collect(),
            camera_of_image,
            layout: SharedLayout::new(free),
            ids: model.cameras.iter().map(|c| c.id).collect(),
        })
    }

    /// The current intrinsics of each camera (in the model's order).
    pub fn intrinsics(&self) -> impl Iterator<Item = &Intrinsics> {
        self.cameras.iter().map(|(_, k)| k)
    }

    fn camera(&self, image: usize) -> &(CameraModel, Intrinsics) {
        &self.cameras[self.camera_of_image[image]]
    }
}

/// d(x, y)/d(pose) and d(x, y)/d(point) from d(x, y)/d(camera-frame point), the rotation `r`
/// and d(R X)/d(angle axis).
#[allow(clippy::type_complexity)]
fn pose_and_point_jacobians(
    r: &[[f64; 3]; 3],
    drx_dw: &[[f64; 3]; 3],
    dxy_dp: &[[f64; 3]; 2],
) -> ([[f64; 6]; 2], [[f64; 3]; 2]) {
    let mut jc = [[0.0; 6]; 2];
    let mut jx = [[0.0; 3]; 2];
    for i in 0..2 {
        for j in 0..3 {
            jc[i][j] = (0..3).map(|m| dxy_dp[i][m] * drx_dw[m][j]).sum();
            jc[i][3 + j] = dxy_dp[i][j];
            jx[i][j] = (0..3).map(|m| dxy_dp[i][m] * r[m][j]).sum();
        }
    }
    (jc, jx)
}

impl Projector<6> for ColmapProjector {
    type Frame = AngleAxisRotation;

    fn frame(&self, _image: usize, params: &[f64; 6]) -> AngleAxisRotation {
        AngleAxisRotation::new(&[params[0], params[1], params[2]])
    }

    fn project_in(
        &self,
        rot: &AngleAxisRotation,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> [f64; 2] {
        let (model, k) = self.camera(image);
        let rx = rot.rotate(point);
        model.project(
            k,
            &[rx[0] + params[3], rx[1] + params[4], rx[2] + params[5]],
        )
    }

    fn project_in_with_jacobians(
        &self,
        rot: &AngleAxisRotation,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; 6]; 2], [[f64; 3]; 2]) {
        let (model, k) = self.camera(image);
        let r = &rot.r;
        let (rx, drx_dw) = rot.rotate_with_jacobian(point);
        let p = [rx[0] + params[3], rx[1] + params[4], rx[2] + params[5]];
        let (xy, dxy_dp, _) = model.project_with_jacobians(k, &p);
        let (jc, jx) = pose_and_point_jacobians(r, &drx_dw, &dxy_dp);
        (xy, jc, jx)
    }

    fn centre(&self, params: &[f64; 6]) -> [f64; 3] {
        let r = angle_axis_matrix(&[params[0], params[1], params[2]]);
        std::array::from_fn(|j| -(r[0][j] * params[3] + r[1][j] * params[4] + r[2][j] * params[5]))
    }

    fn correction_size(&self, d: &[f64; 6], length: f64) -> f64 {
        // f64::max drops a NaN: a correction that is not finite must reach the schedule
        if d.iter().any(|x| x.is_nan()) {
            return f64::NAN;
        }
        let angle = d[0].abs().max(d[1].abs()).max(d[2].abs());
        let shift = d[3].abs().max(d[4].abs()).max(d[5].abs());
        shift.max(angle * length)
    }

    fn shared_count(&self) -> usize {
        self.layout.count()
    }

    fn shared_width(&self) -> usize {
        self.layout.width()
    }

    fn shared_names(&self) -> Vec<String> {
        let ids: Vec<String> = self.ids.iter().map(|id| id.to_string()).collect();
        self.layout
            .names(&ids, |c, k| self.cameras[c].0.param_names()[k].to_string())
    }

    fn shared_values(&self) -> Vec<f64> {
        self.layout
            .values(self.cameras.iter().map(|(_, k)| k.as_slice()))
    }

    fn set_shared(&mut self, values: &[f64]) {
        self.layout.set(
            values,
            self.cameras.iter_mut().map(|(_, k)| k.as_mut_slice()),
        );
    }

    fn project_in_with_all_jacobians(
        &self,
        rot: &AngleAxisRotation,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; 6]; 2], [[f64; 3]; 2], SharedJacobian) {
        let camera = self.camera_of_image[image];
        if !self.layout.is_free(camera) {
            let (xy, jc, jx) = self.project_in_with_jacobians(rot, image, params, point);
            return (xy, jc, jx, SharedJacobian::NONE);
        }
        let (model, k) = self.camera(image);
        let (rx, drx_dw) = rot.rotate_with_jacobian(point);
        let p = [rx[0] + params[3], rx[1] + params[4], rx[2] + params[5]];
        let (xy, dxy_dp, dk) = model.project_with_jacobians(k, &p);
        let (jc, jx) = pose_and_point_jacobians(&rot.r, &drx_dw, &dxy_dp);
        (xy, jc, jx, self.layout.jacobian(camera, [&dk[0], &dk[1]]))
    }

    fn shared_jacobian_in(
        &self,
        rot: &AngleAxisRotation,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> SharedJacobian {
        let camera = self.camera_of_image[image];
        if !self.layout.is_free(camera) {
            return SharedJacobian::NONE;
        }
        let (model, k) = self.camera(image);
        let rx = rot.rotate(point);
        let p = [rx[0] + params[3], rx[1] + params[4], rx[2] + params[5]];
        let (_, _, dk) = model.project_with_jacobians(k, &p);
        self.layout.jacobian(camera, [&dk[0], &dk[1]])
    }
}

/// Adjust a COLMAP model (no control, no datum: Levenberg-Marquardt throughout, gauge freedom
/// 7), with image sigma `sigma` (pixels). The poses of the images and the points are
/// unknowns; the intrinsics are held fixed. An image that observes no 3D point is held fixed.
/// The adjusted model has the new poses (quaternions in the hemisphere of the input ones), the
/// new points and, as each point's error, the mean reprojection error of its track.
pub fn adjust_colmap(
    mut model: ColmapModel,
    options: &Options,
    sigma: f64,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<Outcome, Error> {
    options.validate().map_err(BlockError::Options)?;
    model.validate()?;
    let projector =
        ColmapProjector::new(&model, options.intrinsics).map_err(BlockError::Options)?;
    let observations = model.observations();
    let mut rays = vec![0usize; model.points.len()];
    let mut seen = vec![false; model.images.len()];
    for o in &observations {
        rays[o.point as usize] += 1;
        seen[o.image as usize] = true;
    }
    let params: Vec<[f64; 6]> = model
        .images
        .iter()
        .map(|im| {
            let w = quaternion_to_angle_axis(&im.qvec);
            [w[0], w[1], w[2], im.tvec[0], im.tvec[1], im.tvec[2]]
        })
        .collect();
    // An image that observes no 3D point is held fixed.
    let problem = SchurProblem::structure_from_motion(
        params,
        seen.iter().map(|s| !s).collect(),
        model.points.iter().map(|p| p.xyz).collect(),
        observations.iter().map(|o| (o.image, o.point, o.xy)),
        sigma,
        model.images.iter().map(|im| im.name.clone()).collect(),
        model.points.iter().map(|p| p.id.to_string()).collect(),
    )?;
    let mut schur = SchurModel::new(problem, projector, options, StepRule::LevenbergMarquardt)
        .map_err(BlockError::Options)?;
    let adjustment = run_schedule(&mut schur, options, observer);
    for (camera, k) in model.cameras.iter_mut().zip(schur.projector().intrinsics()) {
        let n = camera.params.len();
        camera.params.copy_from_slice(&k[..n]);
    }
    let adjusted = schur.problem();
    for (im, c) in model.images.iter_mut().zip(&adjusted.params) {
        let mut q = angle_axis_to_quaternion(&[c[0], c[1], c[2]]);
        let dot: f64 = q.iter().zip(&im.qvec).map(|(a, b)| a * b).sum();
        if dot < 0.0 {
            q = q.map(|x| -x);
        }
        im.qvec = q;
        im.tvec = [c[3], c[4], c[5]];
    }
    for (p, x) in model.points.iter_mut().zip(&adjusted.points) {
        p.xyz = *x;
    }
    // Each point's error: the mean reprojection error of its track, as COLMAP defines it.
    let a = &adjustment;
    if a.offsets.len() > observations.len() {
        let mut sum = vec![0.0; model.points.len()];
        for (g, o) in observations.iter().enumerate() {
            let v = a.v(g);
            sum[o.point as usize] += v.iter().map(|x| x * x).sum::<f64>().sqrt();
        }
        for ((p, s), &n) in model.points.iter_mut().zip(&sum).zip(&rays) {
            if n > 0 && s.is_finite() {
                p.error = s / n as f64;
            }
        }
    }
    Ok(Outcome::new(
        adjustment,
        &mut schur,
        Scene::Colmap(model),
        Vec::new(),
        options,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::quaternion_matrix;
    use crate::io::{ColmapCamera, ColmapFormat, ColmapImage, ColmapPoint2D, ColmapPoint3D};
    use crate::robust::{Method, Status};

    /// The camera-frame point R(w) X + t of a pose [w, t].
    fn camera_point(params: &[f64; 6], point: &[f64; 3]) -> [f64; 3] {
        let rx = AngleAxisRotation::new(&[params[0], params[1], params[2]]).rotate(point);
        [rx[0] + params[3], rx[1] + params[4], rx[2] + params[5]]
    }

    #[test]
    fn projector_jacobians_match_finite_differences() {
        let model = ColmapModel {
            folder: Default::default(),
            format: ColmapFormat::Text,
            cameras: vec![ColmapCamera {
                id: 1,
                model: CameraModel::OpenCv,
                width: 100,
                height: 100,
                params: vec![500.0, 510.0, 50.0, 48.0, -0.2, 0.05, 0.001, -0.002],
            }],
            images: vec![],
            points: vec![],
        };
        let mut proj = ColmapProjector::new(&model, IntrinsicsChoice::All).unwrap();
        proj.camera_of_image = vec![0];
        let c = [0.2, -0.3, 0.1, 0.3, -0.2, 4.0];
        let x = [0.5, -0.4, 1.0];
        let (xy, jc, jx) = proj.project_with_jacobians(0, &c, &x);
        assert_eq!(xy, proj.project(0, &c, &x));
        for j in 0..6 {
            let (mut a, mut b) = (c, c);
            a[j] += 1e-6;
            b[j] -= 1e-6;
            let (pa, pb) = (proj.project(0, &a, &x), proj.project(0, &b, &x));
            for i in 0..2 {
                let fd = (pa[i] - pb[i]) / 2e-6;
                assert!(
                    (fd - jc[i][j]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "pose {j}: {fd} vs {}",
                    jc[i][j]
                );
            }
        }
        for j in 0..3 {
            let (mut a, mut b) = (x, x);
            a[j] += 1e-6;
            b[j] -= 1e-6;
            let (pa, pb) = (proj.project(0, &c, &a), proj.project(0, &c, &b));
            for i in 0..2 {
                let fd = (pa[i] - pb[i]) / 2e-6;
                assert!(
                    (fd - jx[i][j]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "point {j}: {fd} vs {}",
                    jx[i][j]
                );
            }
        }
        // The shared intrinsics: every one of the eight, against central differences.
        let sj = proj.shared_jacobian(0, &c, &x);
        // All three Jacobians in one go are the same numbers.
        let frame = proj.frame(0, &c);
        let (xy1, jc1, jx1, sj1) = proj.project_in_with_all_jacobians(&frame, 0, &c, &x);
        assert_eq!((xy1, jc1, jx1), (xy, jc, jx));
        assert_eq!((sj1.start, sj1.count, sj1.d), (sj.start, sj.count, sj.d));
        assert_eq!((sj.start, sj.count), (0, 8));
        let k0 = proj.shared_values();
        for j in 0..8 {
            let h = 1e-6 * k0[j].abs().max(1e-3);
            let (mut a, mut b) = (k0.clone(), k0.clone());
            a[j] += h;
            b[j] -= h;
            proj.set_shared(&a);
            let pa = proj.project(0, &c, &x);
            proj.set_shared(&b);
            let pb = proj.project(0, &c, &x);
            for i in 0..2 {
                let fd = (pa[i] - pb[i]) / (2.0 * h);
                assert!(
                    (fd - sj.d[i][j]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "intrinsic {j}: {fd} vs {}",
                    sj.d[i][j]
                );
            }
        }
        proj.set_shared(&k0);
        let only = ColmapProjector::new(&model, IntrinsicsChoice::FocalAndDistortion).unwrap();
        assert_eq!(
            only.shared_names(),
            ["1.fx", "1.fy", "1.k1", "1.k2", "1.p1", "1.p2"]
        );
        // The centre projects nowhere: R C + t = 0.
        let centre = proj.centre(&c);
        let p = camera_point(&c, &centre);
        assert!(p.iter().all(|v| v.abs() < 1e-12));
    }

    /// Exact observations of a ring of images: least squares returns the model unchanged
    /// (to rounding), and the quaternions keep their hemisphere.
    #[test]
    fn exact_model_stays_put() {
        let camera = ColmapCamera {
            id: 3,
            model: CameraModel::SimpleRadial,
            width: 800,
            height: 600,
            params: vec![700.0, 400.0, 300.0, -0.05],
        };
        let mut points = Vec::new();
        for k in 0..40u64 {
            let f = k as f64;
            points.push(ColmapPoint3D {
                id: 1000 + k,
                xyz: [(f * 0.37).sin(), (f * 0.73).cos(), 0.5 * (f * 1.3).sin()],
                rgb: [1, 2, 3],
                error: 0.0,
                track: Vec::new(),
            });
        }
        let mut images = Vec::new();
        for i in 0..5u32 {
            let a = 0.15 * (i as f64 - 2.0);
            // Rotation about y by a; the camera 5 units from the origin on its -z side.
            let mut q = [(a / 2.0).cos(), 0.0, (a / 2.0).sin(), 0.0];
            if i == 1 {
                q = q.map(|x| -x);
            }
            let t = [0.1 * i as f64, -0.05, 5.0];
            let r = quaternion_matrix(&q);
            let mut points2d = Vec::new();
            for (j, p) in points.iter_mut().enumerate() {
                let x = p.xyz;
                let pc: [f64; 3] = std::array::from_fn(|m| {
                    r[m][0] * x[0] + r[m][1] * x[1] + r[m][2] * x[2] + t[m]
                });
                let xy = camera.model.project(&camera.intrinsics(), &pc);
                if j % 7 == 0 {
                    points2d.push(ColmapPoint2D {
                        xy: [1.0, 1.0],
                        point3d: None,
                    });
                }
                p.track.push((10 + i, points2d.len() as u32));
                points2d.push(ColmapPoint2D {
                    xy,
                    point3d: Some(p.id),
                });
            }
            images.push(ColmapImage {
                id: 10 + i,
                qvec: q,
                tvec: t,
                camera_id: 3,
                name: format!("im{i}.jpg"),
                points2d,
            });
        }
        let model = ColmapModel {
            folder: Default::default(),
            format: ColmapFormat::Binary,
            cameras: vec![camera],
            images,
            points,
        };
        let options = Options {
            method: Method::LeastSquares,
            ..crate::io::colmap_options()
        };
        let out = adjust_colmap(model.clone(), &options, 1.0, &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        assert_eq!(out.adjustment.status, Status::Converged);
        assert!(out.image_cost(false) < 1e-12);
        let Scene::Colmap(adjusted) = &out.scene else {
            panic!("not a COLMAP scene")
        };
        for (a, b) in adjusted.images.iter().zip(&model.images) {
            for k in 0..4 {
                assert!(
                    (a.qvec[k] - b.qvec[k]).abs() < 1e-9,
                    "{:?} {:?}",
                    a.qvec,
                    b.qvec
                );
            }
        }
        assert!(adjusted.points.iter().all(|p| p.error < 1e-6));
        let labels = out.group_labels();
        assert_eq!(labels.len(), 200);
        assert_eq!(
            (labels[0].1.as_str(), labels[0].2.as_str()),
            ("im0.jpg", "1000")
        );
        assert_eq!(out.image_columns().len(), out.image_rows(1.0)[0].1.len());
        // A one-ray point is refused, naming its id.
        let mut one = model;
        for im in &mut one.images[1..] {
            for p in &mut im.points2d {
                if p.point3d == Some(1000) {
                    p.point3d = None;
                }
            }
        }
        one.points[0].track.truncate(1);
        match adjust_colmap(one, &options, 1.0, &mut |_| ControlFlow::Continue(())) {
            Err(Error::Block(BlockError::SingleRay(point))) => assert_eq!(point, "1000"),
            other => panic!("{:?}", other.map(|o| o.adjustment.status)),
        }
    }
}
