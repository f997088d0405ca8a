//! Baarda's reliability measures of each observation group from its redundancy number, for any
//! model that provides redundancy numbers (optional outputs, docs/precision.md).

use serde::Serialize;

use super::schedule::GroupInfo;

/// Non-centrality of the w-test for alpha0 = 0.1 % (two-sided) and power beta0 = 80 %:
/// 3.29 + 0.84 (Baarda's B-method values).
pub const DELTA0: f64 = 4.13;

/// Critical value of the w-test for alpha0 = 0.1 %.
pub const W_CRITICAL: f64 = 3.29;

/// Reliability of one observation group.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GroupReliability {
    /// Redundancy number: the sum over the components of diag(Q_vv P), in [0, components].
    pub redundancy: f64,
    /// Baarda's w-test: sqrt(ap) r / (sigma_ref sqrt(rbar)), rbar the redundancy per component.
    pub w: f64,
    /// Pope's tau: the same with the estimated sigma0.
    pub tau: f64,
    /// Minimal detectable bias of one component (observation units): DELTA0 sigma / sqrt(rbar).
    pub mdb: f64,
    /// Displacement of the group's object point caused by a bias of `mdb` (object units).
    pub mdb_effect: f64,
}

/// The reliability of every group. `r` is the group residual (RMS of its components),
/// `influence` the point displacement per unit bias; a group with no redundancy (a component
/// nothing else checks) gets NaN tests and an infinite bias.
pub fn reliability(
    groups: &[GroupInfo],
    r: &[f64],
    redundancy: &[f64],
    influence: &[f64],
    sigma_ref: f64,
    sigma0: f64,
) -> Vec<GroupReliability> {
    groups
        .iter()
        .enumerate()
        .map(|(g, info)| {
            let rbar = redundancy[g] / info.components as f64;
            let standard = info.ap.sqrt() * r[g];
            let sigma = sigma_ref / info.ap.sqrt();
            if !(rbar > 1e-12) {
                return GroupReliability {
                    redundancy: redundancy[g],
                    w: f64::NAN,
                    tau: f64::NAN,
                    mdb: f64::INFINITY,
                    mdb_effect: f64::INFINITY,
                };
            }
            let mdb = DELTA0 * sigma / rbar.sqrt();
            GroupReliability {
                redundancy: redundancy[g],
                w: standard / (sigma_ref * rbar.sqrt()),
                tau: standard / (sigma0 * rbar.sqrt()),
                mdb,
                mdb_effect: mdb * influence[g],
            }
        })
        .collect()
}

/// Mean, 95th percentile and maximum of a sample of errors (of an approximation against the
/// exact values on the same groups).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorSummary {
    /// Size of the sample.
    pub count: usize,
    /// Mean error.
    pub mean: f64,
    /// 95th percentile (nearest rank).
    pub p95: f64,
    /// Largest error.
    pub max: f64,
}

impl ErrorSummary {
    /// The summary of `errors`; NaN statistics for an empty sample.
    pub fn of(errors: &[f64]) -> ErrorSummary {
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len();
        if n == 0 {
            return ErrorSummary {
                count: 0,
                mean: f64::NAN,
                p95: f64::NAN,
                max: f64::NAN,
            };
        }
        // Nearest rank: the smallest value with at least 95 % of the sample at or below it.
        let rank = (0.95 * n as f64).ceil() as usize;
        ErrorSummary {
            count: n,
            mean: sorted.iter().sum::<f64>() / n as f64,
            p95: sorted[rank.clamp(1, n) - 1],
            max: sorted[n - 1],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robust::GroupKind;

    #[test]
    fn one_component_follows_the_textbook_formulas() {
        // sigma = 0.01 (ap = 0.25 for sigma_ref 0.005), redundancy 0.5, residual 0.02.
        let g = GroupInfo {
            kind: GroupKind::Other,
            components: 1,
            ap: 0.25,
            rays: 0,
        };
        let out = reliability(&[g], &[0.02], &[0.5], &[0.3], 0.005, 0.01);
        let q = out[0];
        assert!((q.w - 0.02 / (0.01 * 0.5f64.sqrt())).abs() < 1e-12);
        assert!((q.tau - 0.5 * 0.02 / (0.01 * 0.5f64.sqrt())).abs() < 1e-12);
        assert!((q.mdb - 4.13 * 0.01 / 0.5f64.sqrt()).abs() < 1e-12);
        assert!((q.mdb_effect - q.mdb * 0.3).abs() < 1e-12);
    }

    #[test]
    fn error_summary_uses_the_nearest_rank() {
        let errors: Vec<f64> = (1..=40).rev().map(f64::from).collect();
        let s = ErrorSummary::of(&errors);
        assert_eq!((s.count, s.p95, s.max), (40, 38.0, 40.0));
        assert!((s.mean - 20.5).abs() < 1e-12);
        assert!(ErrorSummary::of(&[]).mean.is_nan());
    }

    #[test]
    fn an_uncontrolled_group_is_not_testable() {
        let g = GroupInfo {
            kind: GroupKind::ControlZ,
            components: 1,
            ap: 1.0,
            rays: 0,
        };
        let q = reliability(&[g], &[0.0], &[0.0], &[1.0], 1.0, 1.0)[0];
        assert!(q.w.is_nan() && q.mdb.is_infinite());
    }
}
