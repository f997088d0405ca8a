//! End-to-end in Rust: the bundled example block, least squares against the Danish method.

use std::collections::HashSet;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use krarup_core::{adjust, read_project, Method, Outcome, Status};

fn demo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python/krarup/examples/demo")
}

fn run(method: Method) -> Outcome {
    let project = read_project(&demo_dir()).expect("the demo project reads");
    let options = krarup_core::Options {
        method,
        ..project.options.clone()
    };
    adjust(project.block, &options, &mut |_| ControlFlow::Continue(()))
        .expect("the demo block adjusts")
}

/// (kind, image, point) of every flagged group.
fn flagged(o: &Outcome) -> HashSet<(String, String, String)> {
    let b = o.block().expect("a block");
    let n_obs = b.observations.len();
    (0..o.adjustment.gross.len())
        .filter(|&g| o.adjustment.gross[g])
        .map(|g| {
            if g < n_obs {
                let ob = &b.observations[g];
                (
                    "image".into(),
                    b.images[ob.image.0 as usize].name.clone(),
                    b.points[ob.point.0 as usize].name.clone(),
                )
            } else {
                let (ci, z) = o.control_groups[g - n_obs];
                let kind = if z { "control_z" } else { "control_xy" };
                (
                    kind.into(),
                    String::new(),
                    b.points[b.control[ci].point.0 as usize].name.clone(),
                )
            }
        })
        .collect()
}

#[test]
fn least_squares_flags_nothing_and_leaves_sigma0_inflated() {
    let o = run(Method::LeastSquares);
    assert_eq!(o.adjustment.status, Status::Converged);
    assert!(o.adjustment.gross.iter().all(|g| !g));
    assert!(
        o.adjustment.sigma0 > 3.0 * 0.005,
        "sigma0 {}",
        o.adjustment.sigma0
    );
}

#[test]
fn danish_method_finds_every_planted_error_of_the_demo() {
    let o = run(Method::Danish);
    let a = &o.adjustment;
    assert_eq!(a.status, Status::Converged);
    assert!((a.sigma0 / 0.005 - 1.0).abs() < 0.25, "sigma0 {}", a.sigma0);
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demo_dir().join("truth.json")).unwrap())
            .unwrap();
    let found = flagged(&o);
    let mut planted = HashSet::new();
    for e in truth["errors"].as_array().unwrap() {
        let key = (
            e["kind"].as_str().unwrap().to_string(),
            e["image"].as_str().unwrap_or("").to_string(),
            e["point"].as_str().unwrap().to_string(),
        );
        if e["rays"].as_u64().unwrap() >= 3 {
            assert!(found.contains(&key), "planted error {key:?} not flagged");
        }
        planted.insert(key);
    }
    assert!(
        found.is_subset(&planted),
        "false flags: {:?}",
        found.difference(&planted).collect::<Vec<_>>()
    );
}

#[test]
fn runs_are_identical() {
    let a = run(Method::Danish);
    let b = run(Method::Danish);
    assert_eq!(a.adjustment.p, b.adjustment.p);
    assert_eq!(a.adjustment.sigma0.to_bits(), b.adjustment.sigma0.to_bits());
    assert_eq!(a.block().map(|x| &x.points), b.block().map(|x| &x.points));
}

#[test]
fn every_linear_solver_gives_the_same_adjustment() {
    let project = read_project(&demo_dir()).expect("the demo project reads");
    let run_with = |solver: &str| {
        let mut options = project.options.clone();
        options.set("linear_solver", solver).unwrap();
        options.set("cg_tolerance", "1e-12").unwrap();
        // Every step solved exactly, so that only the linear solver differs.
        options.set("reweighting_tolerance", "0").unwrap();
        adjust(project.block.clone(), &options, &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap()
    };
    let dense = run_with("dense");
    for solver in ["sparse", "iterative"] {
        let other = run_with(solver);
        assert_eq!(other.adjustment.gross, dense.adjustment.gross, "{solver}");
        assert!(
            (other.adjustment.sigma0 / dense.adjustment.sigma0 - 1.0).abs() < 1e-8,
            "{solver}"
        );
        let (a, b) = (other.block().unwrap(), dense.block().unwrap());
        for (p, q) in a.points.iter().zip(&b.points) {
            for k in 0..3 {
                assert!((p.xyz[k] - q.xyz[k]).abs() < 1e-6, "{solver}");
            }
        }
    }
    assert!(run_with("iterative").timings.cg_iterations > 0);
}
