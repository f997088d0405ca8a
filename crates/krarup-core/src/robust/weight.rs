//! The Danish weight function (docs/method.md, "The weight function"), the Lp weights ("Phases") and the
//! M-estimator weights (docs/method.md).

/// Constants of one phase of the weight function.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeightFunction {
    /// Factor k on the standardized residual in the exponential.
    pub k: f64,
    /// Exponent a.
    pub a: f64,
    /// Above this u the polynomial tail replaces the exponential.
    pub u_poly: f64,
    /// Below this u the weight is exactly one.
    pub u_one: f64,
    /// Coefficient of the exponential (0.05 in the paper).
    pub exp_coefficient: f64,
    /// Numerator of the polynomial tail (0.0225 in the paper).
    pub poly_coefficient: f64,
    /// Keep the exponential beyond `u_poly` instead of the polynomial.
    pub continuous_tail: bool,
}

impl WeightFunction {
    /// The weight reduction p(u) for a standardized residual u >= 0.
    pub fn weight(&self, u: f64) -> f64 {
        if u.is_nan() {
            return 0.0;
        }
        if u < self.u_one {
            1.0
        } else if u <= self.u_poly || self.continuous_tail {
            let ku = self.k * u;
            // A whole exponent (the soft phase's 6) by multiplications: powf costs an exp and
            // a log per group, every iteration.
            let power = if self.a == self.a.trunc() && self.a.abs() <= 32.0 {
                ku.powi(self.a as i32)
            } else {
                ku.powf(self.a)
            };
            (-self.exp_coefficient * power).exp()
        } else {
            self.poly_coefficient / u.powi(4)
        }
    }
}

/// The Lp-norm weight of docs/method.md, "Phases" for `t = sqrt(ap) r / sigma_ref` in iteration `i` (from 1).
pub fn lp_weight(t: f64, norm: f64, iteration: usize) -> f64 {
    let floor = 10f64.powi(-(iteration.min(300) as i32));
    t.max(floor).powf(norm - 2.0)
}

/// An M-estimator's weight function of the standardized residual u >= 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Estimator {
    /// Huber: 1 up to k, then k / u.
    Huber {
        /// Tuning constant k.
        k: f64,
    },
    /// Tukey's biweight: (1 - (u/c)^2)^2 up to c, then 0.
    Tukey {
        /// Tuning constant c.
        c: f64,
    },
    /// Cauchy (Lorentz): 1 / (1 + (u/c)^2).
    Cauchy {
        /// Tuning constant c.
        c: f64,
    },
    /// IGG-III (Yang): 1 up to k0, (k0/u) ((k1 - u)/(k1 - k0))^2 up to k1, then 0.
    Igg3 {
        /// End of the full-weight segment.
        k0: f64,
        /// Start of the rejection segment.
        k1: f64,
    },
    /// Iteratively reweighted L1: 1 / max(u, floor).
    L1 {
        /// Floor on u, bounding the weight of tiny residuals.
        floor: f64,
    },
}

impl Estimator {
    /// The weight for a standardized residual u (its sign is ignored; NaN gives 0).
    pub fn weight(&self, u: f64) -> f64 {
        if u.is_nan() {
            return 0.0;
        }
        let u = u.abs();
        match *self {
            Estimator::Huber { k } => {
                if u <= k {
                    1.0
                } else {
                    k / u
                }
            }
            Estimator::Tukey { c } => {
                if u < c {
                    let t = 1.0 - (u / c).powi(2);
                    t * t
                } else {
                    0.0
                }
            }
            Estimator::Cauchy { c } => 1.0 / (1.0 + (u / c).powi(2)),
            Estimator::Igg3 { k0, k1 } => {
                if u <= k0 {
                    1.0
                } else if u <= k1 {
                    (k0 / u) * ((k1 - u) / (k1 - k0)).powi(2)
                } else {
                    0.0
                }
            }
            Estimator::L1 { floor } => 1.0 / u.max(floor),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drastic(continuous_tail: bool) -> WeightFunction {
        WeightFunction {
            k: 1.0,
            a: 4.4,
            u_poly: 3.2,
            u_one: 1.0,
            exp_coefficient: 0.05,
            poly_coefficient: 0.0225,
            continuous_tail,
        }
    }

    fn soft(continuous_tail: bool) -> WeightFunction {
        WeightFunction {
            k: 0.6,
            a: 6.0,
            u_poly: 6.0,
            ..drastic(continuous_tail)
        }
    }

    /// The method's weight table prints six significant digits: allow half a unit in the last one.
    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel.max(5e-6) * b.abs()
    }

    #[test]
    fn drastic_table_of_spec() {
        let f = drastic(false);
        assert_eq!(f.weight(0.99), 1.0);
        assert!(close(f.weight(1.0), 0.951229, 1e-6));
        assert!(close(f.weight(2.0), 0.347981, 1e-6));
        assert!(close(f.weight(3.2), 2.36654e-4, 1e-5));
        assert!(close(f.weight(3.2000001), 2.14577e-4, 1e-5));
    }

    #[test]
    fn soft_table_of_spec() {
        let f = soft(false);
        assert!(close(f.weight(1.0), 0.997670, 1e-6));
        assert!(close(f.weight(2.0), 0.861311, 1e-6));
        assert!(close(f.weight(3.0), 0.182572, 1e-5));
        assert!(close(f.weight(4.0), 7.08356e-5, 1e-5));
        assert!(close(f.weight(6.0), 5.39e-48, 1e-2));
        assert!(close(f.weight(6.01), 1.72459e-5, 1e-5));
    }

    #[test]
    fn continuous_tail_keeps_the_exponential() {
        let f = soft(true);
        assert!(f.weight(6.01) < 1e-47);
        let g = drastic(true);
        assert!(close(
            g.weight(3.3),
            (-0.05f64 * 3.3f64.powf(4.4)).exp(),
            1e-12
        ));
    }

    #[test]
    fn lp_weight_floors_small_residuals() {
        assert!(close(lp_weight(0.5, 1.0, 1), 2.0, 1e-12));
        assert!(close(lp_weight(0.0, 1.0, 2), 100.0, 1e-12));
        assert!(close(lp_weight(4.0, 1.0, 3), 0.25, 1e-12));
    }

    #[test]
    fn estimator_weights_at_known_points() {
        let huber = Estimator::Huber { k: 1.5 };
        assert_eq!(huber.weight(1.5), 1.0);
        assert!(close(huber.weight(3.0), 0.5, 1e-15));
        assert!(close(huber.weight(-6.0), 0.25, 1e-15));
        let tukey = Estimator::Tukey { c: 4.685 };
        assert_eq!(tukey.weight(0.0), 1.0);
        let t = 1.0 - (2.0f64 / 4.685).powi(2);
        assert!(close(tukey.weight(2.0), t * t, 1e-15));
        assert!(close(tukey.weight(2.0), 0.668_733, 1e-6));
        assert_eq!(tukey.weight(4.685), 0.0);
        assert_eq!(tukey.weight(10.0), 0.0);
        let cauchy = Estimator::Cauchy { c: 2.385 };
        assert!(close(cauchy.weight(2.385), 0.5, 1e-15));
        assert!(close(cauchy.weight(3.0 * 2.385), 0.1, 1e-15));
        let igg = Estimator::Igg3 { k0: 1.5, k1: 3.0 };
        assert_eq!(igg.weight(1.5), 1.0);
        assert!(close(igg.weight(2.0), 0.75 * (1.0f64 / 1.5).powi(2), 1e-15));
        assert_eq!(igg.weight(3.0), 0.0);
        assert_eq!(igg.weight(3.5), 0.0);
        let l1 = Estimator::L1 { floor: 0.01 };
        assert!(close(l1.weight(4.0), 0.25, 1e-15));
        assert!(close(l1.weight(0.0), 100.0, 1e-15));
        for e in [huber, tukey, cauchy, igg, l1] {
            assert_eq!(e.weight(f64::NAN), 0.0);
        }
    }
}
