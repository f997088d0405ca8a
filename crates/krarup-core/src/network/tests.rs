use super::*;
use std::ops::ControlFlow;

/// A levelling network: benchmarks A..F, height differences between pairs, A fixed.
fn levelling(
    blunder: f64,
) -> (
    LinearResiduals,
    Vec<f64>,
    Vec<bool>,
    Vec<String>,
    Vec<NetworkGroup>,
) {
    let truth = [100.0, 101.5, 99.2, 102.8, 100.9, 98.7];
    let pairs = [
        (0, 1),
        (1, 2),
        (2, 3),
        (3, 4),
        (4, 5),
        (5, 0),
        (0, 2),
        (1, 3),
        (2, 4),
        (3, 5),
        (0, 3),
        (1, 4),
        (2, 5),
        (0, 4),
        (1, 5),
    ];
    let mut design = Vec::new();
    let mut observed = Vec::new();
    let mut groups = Vec::new();
    for (k, &(a, b)) in pairs.iter().enumerate() {
        design.push((k, b, 1.0));
        design.push((k, a, -1.0));
        let noise = ((k * 37 % 11) as f64 - 5.0) * 0.0004;
        observed.push(truth[b] - truth[a] + noise + if k == 7 { blunder } else { 0.0 });
        groups.push(NetworkGroup {
            kind: GroupKind::Other,
            components: 1,
            sigma: 0.001,
            label: format!("{a}-{b}"),
        });
    }
    let names = (0..6).map(|i| format!("H{i}")).collect();
    let mut x0 = vec![100.0; 6];
    x0[0] = truth[0];
    let fixed = vec![true, false, false, false, false, false];
    let r = LinearResiduals {
        unknowns: 6,
        design,
        observed,
    };
    (r, x0, fixed, names, groups)
}

fn run(blunder: f64, options: &Options) -> NetworkOutcome {
    let (r, x0, fixed, names, groups) = levelling(blunder);
    adjust_network(
        r,
        x0,
        &fixed,
        names,
        &groups,
        None,
        1.0,
        options,
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap()
}

#[test]
fn redundancy_numbers_sum_to_n_minus_u() {
    let out = run(0.0, &Options::default());
    assert_eq!(out.adjustment.status, Status::Converged);
    let sum: f64 = out.redundancy_numbers.iter().sum();
    assert!((sum - (15.0 - 5.0)).abs() < 1e-9, "sum {sum}");
    assert!(out.redundancy_numbers.iter().all(|&r| r > 0.0 && r < 1.0));
    // Unequal weights too: the sum is n - u for any weights.
    let (r, x0, fixed, names, groups) = levelling(0.0);
    let mut model = NetworkModel::new(
        r,
        x0,
        &fixed,
        names,
        &groups,
        None,
        1.0,
        &Options::default(),
    )
    .unwrap();
    let w: Vec<f64> = (0..15).map(|k| 0.1 + k as f64 * 0.3).collect();
    let red = model.redundancy_numbers(&w).unwrap();
    assert!((red.iter().sum::<f64>() - 10.0).abs() < 1e-9);
}

#[test]
fn levelling_blunder_is_flagged_by_danish_only() {
    let out = run(0.05, &Options::default());
    let flagged: Vec<usize> = (0..15).filter(|&k| out.adjustment.gross[k]).collect();
    assert_eq!(flagged, vec![7]);
    assert!((out.adjustment.residuals[7] - 0.05).abs() < 0.003);
    let ls = run(
        0.05,
        &Options {
            method: crate::robust::Method::LeastSquares,
            ..Options::default()
        },
    );
    assert!(ls.adjustment.gross.iter().all(|g| !g));
}

#[test]
fn noise_free_linear_network_is_exact() {
    let (mut r, x0, fixed, names, groups) = levelling(0.0);
    let truth = [100.0, 101.5, 99.2, 102.8, 100.9, 98.7];
    for (k, l) in r.observed.iter_mut().enumerate() {
        let (mut b, mut a) = (0, 0);
        for &(row, c, v) in &r.design {
            if row == k {
                if v > 0.0 {
                    b = c
                } else {
                    a = c
                }
            }
        }
        *l = truth[b] - truth[a];
    }
    let out = adjust_network(
        r,
        x0,
        &fixed,
        names,
        &groups,
        None,
        1.0,
        &Options::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    for i in 0..6 {
        assert!((out.x[i] - truth[i]).abs() < 1e-10);
    }
    assert!(out.adjustment.gross.iter().all(|g| !g));
}

#[test]
fn datum_defect_is_singular_and_named() {
    let (r, x0, _, names, groups) = levelling(0.0);
    let out = adjust_network(
        r,
        x0,
        &[false; 6],
        names,
        &groups,
        None,
        1.0,
        &Options::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(out.adjustment.status, Status::Singular);
    let m = out.adjustment.message.unwrap();
    assert!(
        m.contains("datum defect") && m.contains("H0") && m.contains("H5"),
        "{m}"
    );
}

#[test]
fn unobserved_unknown_is_named() {
    let r = LinearResiduals {
        unknowns: 3,
        design: vec![(0, 0, 1.0), (1, 0, 1.0), (2, 1, 1.0), (3, 1, 1.0)],
        observed: vec![1.0, 1.1, 2.0, 2.1],
    };
    let groups = vec![
        NetworkGroup {
            kind: GroupKind::Other,
            components: 1,
            sigma: 1.0,
            label: String::new(),
        };
        4
    ];
    let names = vec!["a".into(), "b".into(), "c".into()];
    let out = adjust_network(
        r,
        vec![0.0; 3],
        &[false; 3],
        names,
        &groups,
        None,
        1.0,
        &Options::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(out.adjustment.status, Status::Singular);
    assert!(out.adjustment.message.unwrap().contains("'c'"));
}

#[test]
fn sparse_and_dense_agree() {
    let dense = run(0.05, &Options::default());
    let sparse = run(
        0.05,
        &Options {
            linear_solver: LinearSolver::Sparse,
            ..Options::default()
        },
    );
    assert!(sparse.sparse);
    for i in 0..6 {
        assert!((dense.x[i] - sparse.x[i]).abs() < 1e-9);
        assert!((dense.sd_x[i] - sparse.sd_x[i]).abs() < 1e-9);
    }
    let (r, x0, _, names, groups) = levelling(0.0);
    let s = adjust_network(
        r,
        x0,
        &[false; 6],
        names,
        &groups,
        None,
        1.0,
        &Options {
            linear_solver: LinearSolver::Sparse,
            ..Options::default()
        },
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    assert_eq!(s.adjustment.status, Status::Singular);
}

#[test]
fn standard_deviations_follow_the_cofactor_matrix() {
    let ls = Options {
        method: crate::robust::Method::LeastSquares,
        ..Options::default()
    };
    let out = run(0.0, &ls);
    let (r, _, fixed, names, groups) = levelling(0.0);
    let model = NetworkModel::new(
        r,
        out.x.clone(),
        &fixed,
        names,
        &groups,
        None,
        1.0,
        &Options::default(),
    )
    .unwrap();
    let w = vec![1.0; 15];
    let q = model.cofactor(&w).unwrap();
    for k in 0..5 {
        let sd = out.adjustment.sigma0 * q[k * 5 + k].sqrt();
        assert!((sd - out.sd_x[k + 1]).abs() < 1e-12);
    }
    assert_eq!(out.sd_x[0], 0.0);
}

#[test]
fn large_networks_use_the_sparse_cholesky() {
    // A levelling loop of 1200 benchmarks with cross ties, the first fixed.
    let n = 1200;
    let mut design = Vec::new();
    let mut observed = Vec::new();
    let mut row = 0;
    for i in 0..n {
        for j in [(i + 1) % n, (i + 7) % n] {
            design.push((row, j, 1.0));
            design.push((row, i, -1.0));
            observed.push(((j as f64) * 0.37).sin() - ((i as f64) * 0.37).sin());
            row += 1;
        }
    }
    let groups = vec![
        NetworkGroup {
            kind: GroupKind::Other,
            components: 1,
            sigma: 0.001,
            label: String::new(),
        };
        row
    ];
    let mut fixed = vec![false; n];
    fixed[0] = true;
    let mut x0 = vec![0.0; n];
    x0[0] = 0.0;
    let names = (0..n).map(|i| format!("H{i}")).collect();
    let r = LinearResiduals {
        unknowns: n,
        design,
        observed,
    };
    let ls = Options {
        method: crate::robust::Method::LeastSquares,
        ..Options::default()
    };
    let out = adjust_network(r, x0, &fixed, names, &groups, None, 1.0, &ls, &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    assert!(out.sparse);
    assert_eq!(out.adjustment.status, Status::Converged);
    for i in 0..n {
        assert!((out.x[i] - ((i as f64) * 0.37).sin()).abs() < 1e-9);
    }
    let sum: f64 = out.redundancy_numbers.iter().sum();
    assert!((sum - (row - (n - 1)) as f64).abs() < 1e-6, "{sum}");
}
