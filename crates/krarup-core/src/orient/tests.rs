use super::*;
use crate::geometry::{opk_matrix, FrameCamera};
use crate::network::Residuals;
use crate::robust::{Options, Status};
use std::ops::ControlFlow;

fn jacobian_check<R: Residuals>(r: &R, x: &[f64], steps: &[f64]) {
    let n = r.components();
    let mut v = vec![0.0; n];
    let mut trip = Vec::new();
    r.evaluate(x, &mut v, Some(&mut trip)).unwrap();
    let mut jac = vec![vec![0.0; x.len()]; n];
    for (row, c, a) in trip {
        jac[row][c] += a;
    }
    for c in 0..x.len() {
        let (mut xp, mut xm) = (x.to_vec(), x.to_vec());
        xp[c] += steps[c];
        xm[c] -= steps[c];
        let (mut vp, mut vm) = (vec![0.0; n], vec![0.0; n]);
        r.evaluate(&xp, &mut vp, None).unwrap();
        r.evaluate(&xm, &mut vm, None).unwrap();
        for row in 0..n {
            let fd = (vp[row] - vm[row]) / (2.0 * steps[c]);
            let an = jac[row][c];
            assert!(
                (fd - an).abs() < 1e-6 * (1.0 + an.abs()),
                "row {row} unknown {c}: {fd} vs {an}"
            );
        }
    }
}

fn model_and_control() -> (Vec<(String, [f64; 3])>, Vec<ControlRow>, [f64; 7]) {
    let truth = [2.5, 0.05, -0.03, 0.8, 1000.0, 2000.0, 50.0];
    let r = opk_matrix(truth[1], truth[2], truth[3]);
    let model: Vec<[f64; 3]> = vec![
        [0.0, 0.0, 0.0],
        [100.0, 5.0, 2.0],
        [95.0, 110.0, -3.0],
        [-5.0, 100.0, 4.0],
        [50.0, 50.0, 10.0],
        [20.0, 80.0, -6.0],
        [70.0, 20.0, 1.0],
    ];
    let mut out = Vec::new();
    let mut control = Vec::new();
    for (i, m) in model.iter().enumerate() {
        let g: [f64; 3] = std::array::from_fn(|k| {
            truth[4 + k] + truth[0] * (0..3).map(|j| r[k][j] * m[j]).sum::<f64>()
        });
        out.push((format!("P{i}"), *m));
        control.push(ControlRow {
            point: format!("P{i}"),
            xyz: g,
            sigma_xy: Some(0.01),
            sigma_z: Some(0.02),
            check: false,
            line: i + 2,
        });
    }
    (out, control, truth)
}

#[test]
fn similarity_jacobian_matches_finite_differences() {
    let (model, control, truth) = model_and_control();
    let (r, _) = similarity_residuals(&model, &control);
    jacobian_check(&r, &truth, &[1e-6, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4]);
}

#[test]
fn closed_form_similarity_recovers_the_transformation() {
    let (model, control, truth) = model_and_control();
    let pairs: Vec<_> = model
        .iter()
        .zip(&control)
        .map(|(m, c)| (m.1, c.xyz))
        .collect();
    let x = closed_form_similarity(&pairs).unwrap();
    for k in 0..7 {
        assert!(
            (x[k] - truth[k]).abs() < 1e-8 * (1.0 + truth[k].abs()),
            "{k}: {} vs {}",
            x[k],
            truth[k]
        );
    }
    let collinear: Vec<_> = (0..4)
        .map(|i| {
            (
                [i as f64, 2.0 * i as f64, 0.0],
                [i as f64, 2.0 * i as f64, 0.0],
            )
        })
        .collect();
    assert!(closed_form_similarity(&collinear)
        .unwrap_err()
        .contains("collinear"));
}

#[test]
fn absolute_orientation_finds_the_wrong_control_point() {
    let (model, mut control, truth) = model_and_control();
    // Noise of about the sigma, and a 0.5 m error in X of P4.
    for (i, c) in control.iter_mut().enumerate() {
        for k in 0..3 {
            c.xyz[k] += ((i * 7 + k * 3) % 5) as f64 * 0.004 - 0.008;
        }
    }
    control[4].xyz[0] += 0.5;
    let o = orient_absolute(
        &model,
        &control,
        crate::io::AngleUnit::Rad,
        &Options::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    let a = &o.network.adjustment;
    assert_eq!(a.status, Status::Converged);
    let flagged: Vec<(&str, &str)> = (0..a.p.len())
        .filter(|&g| a.gross[g])
        .map(|g| (o.group_kinds[g], o.network.labels[g].as_str()))
        .collect();
    assert_eq!(flagged, vec![("control_xy", "P4")]);
    assert!((o.network.x[0] - truth[0]).abs() < 1e-3);
    let sum: f64 = o.network.redundancy_numbers.iter().sum();
    assert!(sum > 0.0 && sum <= 21.0 - 7.0 + 1e-9);
}

#[test]
fn resection_jacobian_matches_finite_differences() {
    let camera = FrameCamera {
        principal_distance: 153.0,
        x0: 0.01,
        y0: -0.02,
    };
    let eo = [500.0, 300.0, 1200.0, 0.03, -0.02, 0.4];
    let pts = [
        [620.0, 250.0, 35.0],
        [300.0, 500.0, 10.0],
        [700.0, 600.0, -20.0],
    ];
    let points = pts.iter().map(|p| (*p, camera.project(&eo, p))).collect();
    let r = ResectionResiduals {
        camera,
        points,
        distance: 1200.0,
    };
    jacobian_check(&r, &eo, &[1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7]);
}

#[test]
fn y_parallax_jacobian_matches_finite_differences() {
    let rays = vec![
        ([10.0, 20.0, -150.0], [-80.0, 21.0, -150.0]),
        ([-30.0, -40.0, -150.0], [-120.0, -38.0, -150.0]),
        ([50.0, 5.0, -150.0], [-40.0, 7.0, -150.0]),
    ];
    let r = ParallaxResiduals {
        rays,
        distance: 1000.0,
    };
    let x = [90.0, 2.0, -1.5, 0.01, -0.02, 0.03];
    jacobian_check(&r, &x, &[1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7]);
}

#[test]
fn y_parallax_vanishes_for_intersecting_rays() {
    let b = [100.0, 3.0, -2.0];
    let p = [40.0, 30.0, -900.0];
    let d1 = [p[0] / 6.0, p[1] / 6.0, p[2] / 6.0];
    let d2 = [
        (p[0] - b[0]) / 6.0,
        (p[1] - b[1]) / 6.0,
        (p[2] - b[2]) / 6.0,
    ];
    let (q, _) = y_parallax(&b, &d1, &d2).unwrap();
    assert!(q.abs() < 1e-12);
    let m = model_point(&b, &d1, &d2);
    for k in 0..3 {
        assert!((m[k] - p[k]).abs() < 1e-9);
    }
}

#[test]
fn opk_from_matrix_inverts_opk_matrix() {
    let a = opk_from_matrix(&opk_matrix(0.2, -0.3, 2.5));
    assert!((a[0] - 0.2).abs() < 1e-12 && (a[1] + 0.3).abs() < 1e-12 && (a[2] - 2.5).abs() < 1e-12);
}

#[test]
fn dlt_start_recovers_an_oblique_orientation() {
    let camera = FrameCamera {
        principal_distance: 100.0,
        x0: 0.1,
        y0: -0.2,
    };
    // A strongly tilted close-range view of a 3D object.
    let eo = [10.0, -40.0, 15.0, 1.2, 0.3, -0.4];
    let mut points = Vec::new();
    for i in 0..4 {
        for j in 0..3 {
            let p = [i as f64 * 5.0, j as f64 * 4.0, ((i * j) % 3) as f64 * 3.0];
            let pr = camera.project_with_jacobians(&eo, &p);
            assert!(pr.depth > 0.0);
            points.push((p, pr.xy));
        }
    }
    let x = dlt_start(&camera, &points).unwrap();
    for k in 0..6 {
        assert!((x[k] - eo[k]).abs() < 1e-6, "{k}: {} vs {}", x[k], eo[k]);
    }
    let (_, name) = closed_form_start(&camera, &points).unwrap();
    assert_eq!(name, "dlt");
    // Coplanar points: no DLT.
    let flat: Vec<_> = points
        .iter()
        .map(|(p, _)| {
            let q = [p[0], p[1], 0.0];
            (q, camera.project(&eo, &q))
        })
        .collect();
    assert!(dlt_start(&camera, &flat).is_none());
}

#[test]
fn resection_start_refuses_too_few_and_collinear_points() {
    let camera = FrameCamera {
        principal_distance: 150.0,
        x0: 0.0,
        y0: 0.0,
    };
    let eo = [0.0, 0.0, 1000.0, 0.0, 0.0, 0.3];
    let line: Vec<_> = (0..6)
        .map(|i| {
            let p = [i as f64 * 50.0, i as f64 * 20.0, 0.0];
            (p, camera.project(&eo, &p))
        })
        .collect();
    assert!(similarity_start(&camera, &line)
        .unwrap_err()
        .contains("collinear"));
    assert!(similarity_start(&camera, &line[..3])
        .unwrap_err()
        .contains("at least 4"));
    let grid: Vec<_> = (0..6)
        .map(|i| {
            let p = [(i % 3) as f64 * 100.0, (i / 3) as f64 * 100.0, 5.0];
            (p, camera.project(&eo, &p))
        })
        .collect();
    let x = similarity_start(&camera, &grid).unwrap();
    for k in 0..6 {
        assert!((x[k] - eo[k]).abs() < 1e-6, "{k}: {}", x[k]);
    }
}
