//! The options of the reweighting schedule: every constant of the method
//! (docs/method.md), by name.

use std::fmt;
use std::str::FromStr;

use serde::Serialize;

use super::weight::{Estimator, WeightFunction};

/// The reweighting method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Least squares, then the drastic and the soft phase (docs/method.md, "Phases").
    Danish,
    /// Plain least squares, iterated until converged; flags nothing.
    LeastSquares,
    /// Least squares, then iteratively reweighted Lp-norm (docs/method.md, "Phases").
    Lp,
    /// The Danish schedule with residuals standardized by each group's redundancy.
    DanishRedundancy,
    /// Baarda's iterative data snooping: remove the largest w-test above the critical value.
    Snooping,
    /// Least squares, then Huber's M-estimator.
    Huber,
    /// Least squares, then Tukey's biweight.
    Tukey,
    /// Least squares, then the Cauchy M-estimator.
    Cauchy,
    /// Least squares, then Yang's IGG-III scheme.
    Igg3,
    /// Least squares, then iteratively reweighted L1.
    L1,
}

impl Method {
    /// Every method, in the order the documentation lists them.
    pub const ALL: [Method; 10] = [
        Method::Danish,
        Method::LeastSquares,
        Method::Lp,
        Method::DanishRedundancy,
        Method::Snooping,
        Method::Huber,
        Method::Tukey,
        Method::Cauchy,
        Method::Igg3,
        Method::L1,
    ];

    /// The name used in files, on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Method::Danish => "danish",
            Method::LeastSquares => "least_squares",
            Method::Lp => "lp",
            Method::DanishRedundancy => "danish_redundancy",
            Method::Snooping => "snooping",
            Method::Huber => "huber",
            Method::Tukey => "tukey",
            Method::Cauchy => "cauchy",
            Method::Igg3 => "igg3",
            Method::L1 => "l1",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Method::ALL.iter().map(|m| m.name()).collect();
                format!(
                    "unknown method '{s}' (expected one of: {})",
                    names.join(", ")
                )
            })
    }
}

/// How the datum of a photogrammetric block is defined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DatumChoice {
    /// By the ground control (and observed centres, fixed images); refused without enough.
    Control,
    /// Free network: seven orientation parameters of two images held at their approximate
    /// values (a minimal set, stated in the result); ground control is not used.
    Free,
}

impl FromStr for DatumChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "control" => Ok(DatumChoice::Control),
            "free" => Ok(DatumChoice::Free),
            _ => Err(format!("unknown datum '{s}' (expected control or free)")),
        }
    }
}

/// Which COLMAP intrinsics are estimated (shared by the images of each camera).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum IntrinsicsChoice {
    /// All held fixed.
    None,
    /// Focal length(s) and distortion, the principal point held (COLMAP's own default).
    FocalAndDistortion,
    /// Every parameter of the camera model.
    All,
}

impl FromStr for IntrinsicsChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(IntrinsicsChoice::None),
            "focal_and_distortion" => Ok(IntrinsicsChoice::FocalAndDistortion),
            "all" => Ok(IntrinsicsChoice::All),
            _ => Err(format!(
                "unknown intrinsics '{s}' (expected none, focal_and_distortion or all)"
            )),
        }
    }
}

/// The linear solver for the reduced (camera) system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LinearSolver {
    /// Dense for small systems, sparse otherwise.
    Auto,
    /// Dense Cholesky of the reduced system.
    Dense,
    /// Sparse Cholesky (faer), symbolic analysis once.
    Sparse,
    /// Conjugate gradients with the Schur-Jacobi preconditioner (inexact steps).
    Iterative,
}

impl LinearSolver {
    const ALL: [LinearSolver; 4] = [
        LinearSolver::Auto,
        LinearSolver::Dense,
        LinearSolver::Sparse,
        LinearSolver::Iterative,
    ];
    fn name(self) -> &'static str {
        match self {
            LinearSolver::Auto => "auto",
            LinearSolver::Dense => "dense",
            LinearSolver::Sparse => "sparse",
            LinearSolver::Iterative => "iterative",
        }
    }
}

impl fmt::Display for LinearSolver {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for LinearSolver {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        LinearSolver::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                format!("unknown linear_solver '{s}' (expected auto, dense, sparse or iterative)")
            })
    }
}

/// How the precision output is computed (option `precision_method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PrecisionMethod {
    /// Exact while the free reduced unknowns are at most [`EXACT_PRECISION_LIMIT`],
    /// approximate above.
    Auto,
    /// The inverse of the normal equations on the pattern of the reduced system (cost about
    /// the square of the number of images).
    Exact,
    /// The local approximation (cameras known for the points, block Jacobi for the images),
    /// with its error measured on a sample of groups (`precision_sample`).
    Approximate,
}

/// `precision_method = auto` computes the exact precision up to this many free reduced
/// unknowns (free images times the unknowns per image: 3,333 frame images) and the local
/// approximation above: the exact inverse costs about the square of this number.
pub const EXACT_PRECISION_LIMIT: usize = 20_000;

impl PrecisionMethod {
    const ALL: [PrecisionMethod; 3] = [
        PrecisionMethod::Auto,
        PrecisionMethod::Exact,
        PrecisionMethod::Approximate,
    ];
    /// The option's value.
    pub fn name(self) -> &'static str {
        match self {
            PrecisionMethod::Auto => "auto",
            PrecisionMethod::Exact => "exact",
            PrecisionMethod::Approximate => "approximate",
        }
    }
    /// Whether a system with `reduced_unknowns` free image unknowns gets the approximation.
    pub fn approximates(self, reduced_unknowns: usize) -> bool {
        match self {
            PrecisionMethod::Auto => reduced_unknowns > EXACT_PRECISION_LIMIT,
            PrecisionMethod::Exact => false,
            PrecisionMethod::Approximate => true,
        }
    }
}

impl fmt::Display for PrecisionMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for PrecisionMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        PrecisionMethod::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                format!("option 'precision_method': unknown value '{s}' (expected exact, approximate or auto)")
            })
    }
}

/// Options of an adjustment. Every field is a named option that project.toml
/// `[adjustment]` and `--set name=value` can change.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Options {
    /// The reweighting method.
    pub method: Method,
    /// Least-squares iterations before the drastic phase (paper: 2-3).
    pub ls_iterations: usize,
    /// Iteration limit of the method `least_squares`.
    pub ls_max_iterations: usize,
    /// Iterations of the drastic phase.
    pub drastic_iterations: usize,
    /// One extra drastic iteration when sigma0 fell by more than this fraction.
    pub drastic_extra_decrease: f64,
    /// Iteration limit of the soft phase (and of the Lp phase).
    pub soft_max_iterations: usize,
    /// k of the drastic phase.
    pub drastic_k: f64,
    /// a of the drastic phase.
    pub drastic_a: f64,
    /// Polynomial threshold of the drastic phase.
    pub drastic_poly: f64,
    /// k of the soft phase.
    pub soft_k: f64,
    /// a of the soft phase.
    pub soft_a: f64,
    /// Polynomial threshold of the soft phase.
    pub soft_poly: f64,
    /// Below this standardized residual the weight is one.
    pub weight_one_below: f64,
    /// Coefficient of the exponential.
    pub exp_coefficient: f64,
    /// Numerator of the polynomial tail.
    pub poly_coefficient: f64,
    /// Keep the exponential beyond the polynomial threshold, in both phases.
    pub continuous_tail: bool,
    /// Residual multiplier for image points of two-ray object points (drastic phase).
    pub multiplier_two_rays: f64,
    /// Residual multiplier for image points of three-ray object points (drastic phase).
    pub multiplier_three_rays: f64,
    /// Lower bound of the weight in the normal equations (reports use the literal p).
    pub normal_weight_floor: f64,
    /// Upper bound of the weight in the normal equations: only Lp weights exceed one, and
    /// without a bound a residual near zero gets a weight of 10^i that makes the system singular.
    pub normal_weight_ceiling: f64,
    /// Groups with p below this bound do not count in sigma0.
    pub sigma0_min_weight: f64,
    /// Include p in the sigma0 sum.
    pub sigma0_weighted: bool,
    /// Groups with final p below this bound are gross errors.
    pub flag_below: f64,
    /// Convergence: largest point correction below this fraction of the flying height.
    pub convergence_ratio: f64,
    /// Also converged when a step lowers the weighted sum of squares by less than this fraction
    /// (0: off, the largest-correction rule alone; BAL input starts from 1e-6, as Ceres does).
    pub function_tolerance: f64,
    /// In the reweighting phases, solve each step's reduced system only to this relative
    /// residual, by conjugate gradients preconditioned with the last factorised system (0: factorise
    /// every step; BAL and COLMAP input start from 0.1). Least squares is always solved exactly.
    pub reweighting_tolerance: f64,
    /// Norm b of the Lp method.
    pub lp_norm: f64,
    /// Huber's constant k on u.
    pub huber_k: f64,
    /// Tukey's biweight constant c on u.
    pub tukey_c: f64,
    /// The Cauchy constant c on u.
    pub cauchy_c: f64,
    /// IGG-III: end of the full-weight segment.
    pub igg3_k0: f64,
    /// IGG-III: start of the rejection segment.
    pub igg3_k1: f64,
    /// L1: floor on u in the weight 1 / max(u, floor).
    pub l1_floor: f64,
    /// Huber, Cauchy, L1: final |u| above this value is a gross error.
    pub flag_u_above: f64,
    /// Lower bound of a group's mean redundancy number (snooping's w-test).
    pub redundancy_floor: f64,
    /// danish_redundancy: a component is tested against the others while its redundancy at
    /// full weight keeps at least this share of its least-squares value.
    pub testable_share: f64,
    /// Snooping: critical value of the w-test (alpha0 = 0.1 %, two-sided).
    pub snooping_critical: f64,
    /// Snooping: most rounds (one group removed per round).
    pub snooping_max_rounds: usize,
    /// Linear solver of the reduced system.
    pub linear_solver: LinearSolver,
    /// Relative residual at which conjugate gradients stop (iterative linear solver).
    pub cg_tolerance: f64,
    /// Iteration limit of conjugate gradients per solve.
    pub cg_max_iterations: usize,
    /// Levenberg-Marquardt retries of a step that increased the weighted sum of squares.
    pub max_damping_retries: usize,
    /// Also compute standard deviations, redundancy numbers and reliability (needs the inverse
    /// of the normal equations; the method itself does not).
    pub precision: bool,
    /// How the precision is computed: exact, approximate or auto (exact up to
    /// [`EXACT_PRECISION_LIMIT`] free reduced unknowns).
    pub precision_method: PrecisionMethod,
    /// Approximate precision: image groups whose exact redundancy numbers are computed to
    /// measure the approximation's error (seeded sample; 0: not measured).
    pub precision_sample: usize,
    /// COLMAP models: which intrinsics to estimate.
    pub intrinsics: IntrinsicsChoice,
    /// Projects: the datum.
    pub datum: DatumChoice,
    /// sigma0 in the standardized residuals is at least this fraction of sigma_ref (exact
    /// data: sigma0 = 0 would make u = 0/0).
    pub sigma0_floor: f64,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            method: Method::Danish,
            ls_iterations: 3,
            ls_max_iterations: 10,
            drastic_iterations: 2,
            drastic_extra_decrease: 0.20,
            soft_max_iterations: 10,
            drastic_k: 1.0,
            drastic_a: 4.4,
            drastic_poly: 3.2,
            soft_k: 0.6,
            soft_a: 6.0,
            soft_poly: 6.0,
            weight_one_below: 1.0,
            exp_coefficient: 0.05,
            poly_coefficient: 0.0225,
            continuous_tail: false,
            multiplier_two_rays: 1.6,
            multiplier_three_rays: 1.3,
            normal_weight_floor: 1e-10,
            normal_weight_ceiling: 1e4,
            sigma0_min_weight: 0.1,
            sigma0_weighted: true,
            flag_below: 0.1,
            convergence_ratio: 1e-5,
            function_tolerance: 0.0,
            reweighting_tolerance: 0.0,
            lp_norm: 1.0,
            huber_k: 1.5,
            tukey_c: 4.685,
            cauchy_c: 2.385,
            igg3_k0: 1.5,
            igg3_k1: 3.0,
            l1_floor: 0.01,
            flag_u_above: 3.29,
            redundancy_floor: 0.1,
            testable_share: 0.1,
            snooping_critical: 3.29,
            snooping_max_rounds: 100,
            linear_solver: LinearSolver::Auto,
            cg_tolerance: 1e-8,
            cg_max_iterations: 500,
            max_damping_retries: 10,
            precision: false,
            precision_method: PrecisionMethod::Auto,
            precision_sample: 256,
            intrinsics: IntrinsicsChoice::None,
            datum: DatumChoice::Control,
            sigma0_floor: 1e-9,
        }
    }
}

fn parse_number(name: &str, value: &str) -> Result<f64, String> {
    value
        .trim()
        .parse()
        .map_err(|_| format!("option '{name}': '{value}' is not a number"))
}

fn parse_count(name: &str, value: &str) -> Result<usize, String> {
    let v = parse_number(name, value)?;
    if v >= 0.0 && v.fract() == 0.0 && v < 1e9 {
        Ok(v as usize)
    } else {
        Err(format!(
            "option '{name}': expected a whole number >= 0, got '{value}'"
        ))
    }
}

fn parse_bool(name: &str, value: &str) -> Result<bool, String> {
    match value.trim() {
        "true" | "1" | "yes" => Ok(true),
        "false" | "0" | "no" => Ok(false),
        _ => Err(format!(
            "option '{name}': expected true or false, got '{value}'"
        )),
    }
}

impl Options {
    /// The names of all options, as accepted by [`Options::set`].
    pub const NAMES: [&'static str; 48] = [
        "method",
        "ls_iterations",
        "ls_max_iterations",
        "drastic_iterations",
        "drastic_extra_decrease",
        "soft_max_iterations",
        "drastic_k",
        "drastic_a",
        "drastic_poly",
        "soft_k",
        "soft_a",
        "soft_poly",
        "weight_one_below",
        "exp_coefficient",
        "poly_coefficient",
        "continuous_tail",
        "multiplier_two_rays",
        "multiplier_three_rays",
        "normal_weight_floor",
        "normal_weight_ceiling",
        "sigma0_min_weight",
        "sigma0_weighted",
        "flag_below",
        "convergence_ratio",
        "function_tolerance",
        "reweighting_tolerance",
        "lp_norm",
        "huber_k",
        "tukey_c",
        "cauchy_c",
        "igg3_k0",
        "igg3_k1",
        "l1_floor",
        "flag_u_above",
        "redundancy_floor",
        "testable_share",
        "snooping_critical",
        "snooping_max_rounds",
        "linear_solver",
        "cg_tolerance",
        "cg_max_iterations",
        "max_damping_retries",
        "precision",
        "precision_method",
        "precision_sample",
        "intrinsics",
        "datum",
        "sigma0_floor",
    ];

    /// Set one option from its textual value (`--set name=value`, project.toml). Values are
    /// checked together by [`Options::validate`] once all are set.
    pub fn set(&mut self, name: &str, value: &str) -> Result<(), String> {
        let v = value;
        match name {
            "method" => self.method = v.trim().parse()?,
            "ls_iterations" => self.ls_iterations = parse_count(name, v)?,
            "ls_max_iterations" => self.ls_max_iterations = parse_count(name, v)?,
            "drastic_iterations" => self.drastic_iterations = parse_count(name, v)?,
            "drastic_extra_decrease" => self.drastic_extra_decrease = parse_number(name, v)?,
            "soft_max_iterations" => self.soft_max_iterations = parse_count(name, v)?,
            "drastic_k" => self.drastic_k = parse_number(name, v)?,
            "drastic_a" => self.drastic_a = parse_number(name, v)?,
            "drastic_poly" => self.drastic_poly = parse_number(name, v)?,
            "soft_k" => self.soft_k = parse_number(name, v)?,
            "soft_a" => self.soft_a = parse_number(name, v)?,
            "soft_poly" => self.soft_poly = parse_number(name, v)?,
            "weight_one_below" => self.weight_one_below = parse_number(name, v)?,
            "exp_coefficient" => self.exp_coefficient = parse_number(name, v)?,
            "poly_coefficient" => self.poly_coefficient = parse_number(name, v)?,
            "continuous_tail" => self.continuous_tail = parse_bool(name, v)?,
            "multiplier_two_rays" => self.multiplier_two_rays = parse_number(name, v)?,
            "multiplier_three_rays" => self.multiplier_three_rays = parse_number(name, v)?,
            "normal_weight_floor" => self.normal_weight_floor = parse_number(name, v)?,
            "normal_weight_ceiling" => self.normal_weight_ceiling = parse_number(name, v)?,
            "sigma0_min_weight" => self.sigma0_min_weight = parse_number(name, v)?,
            "sigma0_weighted" => self.sigma0_weighted = parse_bool(name, v)?,
            "flag_below" => self.flag_below = parse_number(name, v)?,
            "convergence_ratio" => self.convergence_ratio = parse_number(name, v)?,
            "lp_norm" => self.lp_norm = parse_number(name, v)?,
            "function_tolerance" => self.function_tolerance = parse_number(name, v)?,
            "reweighting_tolerance" => self.reweighting_tolerance = parse_number(name, v)?,
            "huber_k" => self.huber_k = parse_number(name, v)?,
            "tukey_c" => self.tukey_c = parse_number(name, v)?,
            "cauchy_c" => self.cauchy_c = parse_number(name, v)?,
            "igg3_k0" => self.igg3_k0 = parse_number(name, v)?,
            "igg3_k1" => self.igg3_k1 = parse_number(name, v)?,
            "l1_floor" => self.l1_floor = parse_number(name, v)?,
            "flag_u_above" => self.flag_u_above = parse_number(name, v)?,
            "redundancy_floor" => self.redundancy_floor = parse_number(name, v)?,
            "testable_share" => self.testable_share = parse_number(name, v)?,
            "snooping_critical" => self.snooping_critical = parse_number(name, v)?,
            "snooping_max_rounds" => self.snooping_max_rounds = parse_count(name, v)?,
            "linear_solver" => self.linear_solver = v.trim().parse()?,
            "cg_tolerance" => self.cg_tolerance = parse_number(name, v)?,
            "cg_max_iterations" => self.cg_max_iterations = parse_count(name, v)?,
            "max_damping_retries" => self.max_damping_retries = parse_count(name, v)?,
            "precision" => self.precision = parse_bool(name, v)?,
            "precision_method" => self.precision_method = v.trim().parse()?,
            "precision_sample" => self.precision_sample = parse_count(name, v)?,
            "intrinsics" => self.intrinsics = v.trim().parse()?,
            "datum" => self.datum = v.trim().parse()?,
            "sigma0_floor" => self.sigma0_floor = parse_number(name, v)?,
            _ => {
                return Err(format!(
                    "unknown option '{name}' (known: {})",
                    Self::NAMES.join(", ")
                ))
            }
        }
        Ok(())
    }

    /// Check that the values make sense together.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("drastic_a", self.drastic_a),
            ("soft_a", self.soft_a),
            ("drastic_k", self.drastic_k),
            ("soft_k", self.soft_k),
            ("drastic_poly", self.drastic_poly),
            ("soft_poly", self.soft_poly),
            ("exp_coefficient", self.exp_coefficient),
            ("poly_coefficient", self.poly_coefficient),
            ("convergence_ratio", self.convergence_ratio),
            ("multiplier_two_rays", self.multiplier_two_rays),
            ("multiplier_three_rays", self.multiplier_three_rays),
            ("lp_norm", self.lp_norm),
            ("huber_k", self.huber_k),
            ("tukey_c", self.tukey_c),
            ("cauchy_c", self.cauchy_c),
            ("igg3_k0", self.igg3_k0),
            ("igg3_k1", self.igg3_k1),
            ("l1_floor", self.l1_floor),
            ("flag_u_above", self.flag_u_above),
            ("snooping_critical", self.snooping_critical),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(format!(
                    "option '{name}' must be a positive number, got {value}"
                ));
            }
        }
        if self.cg_max_iterations == 0 {
            return Err("option 'cg_max_iterations' must be at least 1".into());
        }
        let unit = [
            ("cg_tolerance", self.cg_tolerance),
            ("function_tolerance", self.function_tolerance),
            ("reweighting_tolerance", self.reweighting_tolerance),
            ("drastic_extra_decrease", self.drastic_extra_decrease),
            ("normal_weight_floor", self.normal_weight_floor),
            ("sigma0_min_weight", self.sigma0_min_weight),
            ("sigma0_floor", self.sigma0_floor),
            ("flag_below", self.flag_below),
        ];
        for (name, value) in unit {
            if !(0.0..1.0).contains(&value) {
                return Err(format!("option '{name}' must lie in [0, 1), got {value}"));
            }
        }
        if !(self.normal_weight_ceiling.is_finite() && self.normal_weight_ceiling >= 1.0) {
            return Err(format!(
                "option 'normal_weight_ceiling' must be at least 1, got {}",
                self.normal_weight_ceiling
            ));
        }
        if !(self.weight_one_below.is_finite() && self.weight_one_below >= 0.0) {
            return Err("option 'weight_one_below' must be >= 0".into());
        }
        if self.igg3_k0 >= self.igg3_k1 {
            return Err(format!(
                "option 'igg3_k0' ({}) must be smaller than 'igg3_k1' ({})",
                self.igg3_k0, self.igg3_k1
            ));
        }
        if !(self.redundancy_floor > 0.0 && self.redundancy_floor <= 1.0) {
            return Err(format!(
                "option 'redundancy_floor' must lie in (0, 1], got {}",
                self.redundancy_floor
            ));
        }
        if !(self.testable_share > 0.0 && self.testable_share <= 1.0) {
            return Err(format!(
                "option 'testable_share' must lie in (0, 1], got {}",
                self.testable_share
            ));
        }
        if self.snooping_max_rounds == 0 {
            return Err("option 'snooping_max_rounds' must be at least 1".into());
        }
        if self.ls_max_iterations == 0 || self.soft_max_iterations == 0 {
            return Err("iteration limits must be at least 1".into());
        }
        let danish_like = matches!(self.method, Method::Danish | Method::DanishRedundancy);
        if danish_like && self.drastic_iterations == 0 {
            return Err("option 'drastic_iterations' must be at least 1".into());
        }
        if !matches!(self.method, Method::LeastSquares | Method::Snooping)
            && self.ls_iterations == 0
        {
            return Err(format!("option 'ls_iterations' must be at least 1 for the method {}: the first weights need a sigma0", self.method));
        }
        Ok(())
    }

    /// The weight function of the drastic phase.
    pub fn drastic(&self) -> WeightFunction {
        WeightFunction {
            k: self.drastic_k,
            a: self.drastic_a,
            u_poly: self.drastic_poly,
            u_one: self.weight_one_below,
            exp_coefficient: self.exp_coefficient,
            poly_coefficient: self.poly_coefficient,
            continuous_tail: self.continuous_tail,
        }
    }

    /// The M-estimator of `method`, if it is one.
    pub fn estimator(&self) -> Option<Estimator> {
        Some(match self.method {
            Method::Huber => Estimator::Huber { k: self.huber_k },
            Method::Tukey => Estimator::Tukey { c: self.tukey_c },
            Method::Cauchy => Estimator::Cauchy { c: self.cauchy_c },
            Method::Igg3 => Estimator::Igg3 {
                k0: self.igg3_k0,
                k1: self.igg3_k1,
            },
            Method::L1 => Estimator::L1 {
                floor: self.l1_floor,
            },
            _ => return None,
        })
    }

    /// The weight function of the soft phase.
    pub fn soft(&self) -> WeightFunction {
        WeightFunction {
            k: self.soft_k,
            a: self.soft_a,
            u_poly: self.soft_poly,
            ..self.drastic()
        }
    }
}

/// One option as `krarup options` lists it: its name, the values it accepts and what it means
/// (the default comes from [`Options::default`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OptionInfo {
    /// The name of [`Options::set`].
    pub name: &'static str,
    /// The values [`Options::set`] and [`Options::validate`] accept.
    pub range: &'static str,
    /// What it does, in one line.
    pub meaning: &'static str,
}

/// Every option, in the order of [`Options::NAMES`].
pub const OPTION_TABLE: [OptionInfo; 48] = [
        OptionInfo {
            name: "method",
            range: "one of the 10 of --method (danish, lp, huber, ...)",
            meaning: "the reweighting method",
        },
        OptionInfo {
            name: "ls_iterations",
            range: "whole >= 0 (>= 1 but for least_squares, snooping)",
            meaning: "least-squares iterations before the reweighting phases",
        },
        OptionInfo {
            name: "ls_max_iterations",
            range: "whole >= 1",
            meaning: "iteration limit of the method least_squares",
        },
        OptionInfo {
            name: "drastic_iterations",
            range: "whole >= 0 (>= 1 for danish methods)",
            meaning: "iterations of the drastic phase",
        },
        OptionInfo {
            name: "drastic_extra_decrease",
            range: "[0, 1)",
            meaning: "one extra drastic iteration when sigma0 fell by more than this fraction",
        },
        OptionInfo {
            name: "soft_max_iterations",
            range: "whole >= 1",
            meaning: "iteration limit of the soft phase (and of every reweighting phase)",
        },
        OptionInfo {
            name: "drastic_k",
            range: "> 0",
            meaning: "k of the drastic weight function",
        },
        OptionInfo {
            name: "drastic_a",
            range: "> 0",
            meaning: "a of the drastic weight function",
        },
        OptionInfo {
            name: "drastic_poly",
            range: "> 0",
            meaning: "u where the drastic function turns polynomial",
        },
        OptionInfo {
            name: "soft_k",
            range: "> 0",
            meaning: "k of the soft weight function",
        },
        OptionInfo {
            name: "soft_a",
            range: "> 0",
            meaning: "a of the soft weight function",
        },
        OptionInfo {
            name: "soft_poly",
            range: "> 0",
            meaning: "u where the soft function turns polynomial",
        },
        OptionInfo {
            name: "weight_one_below",
            range: ">= 0",
            meaning: "below this standardized residual the weight is one",
        },
        OptionInfo {
            name: "exp_coefficient",
            range: "> 0",
            meaning: "coefficient of the exponential",
        },
        OptionInfo {
            name: "poly_coefficient",
            range: "> 0",
            meaning: "numerator of the polynomial tail",
        },
        OptionInfo {
            name: "continuous_tail",
            range: "true | false",
            meaning: "keep the exponential beyond the polynomial threshold",
        },
        OptionInfo {
            name: "multiplier_two_rays",
            range: "> 0",
            meaning: "residual multiplier for image points of two-ray points (drastic phase)",
        },
        OptionInfo {
            name: "multiplier_three_rays",
            range: "> 0",
            meaning: "residual multiplier for image points of three-ray points (drastic phase)",
        },
        OptionInfo {
            name: "normal_weight_floor",
            range: "[0, 1)",
            meaning: "lower bound of the weight in the normal equations",
        },
        OptionInfo {
            name: "normal_weight_ceiling",
            range: ">= 1",
            meaning: "upper bound of the weight in the normal equations (Lp)",
        },
        OptionInfo {
            name: "sigma0_min_weight",
            range: "[0, 1)",
            meaning: "groups with p below this bound do not count in sigma0",
        },
        OptionInfo {
            name: "sigma0_weighted",
            range: "true | false",
            meaning: "include p in the sigma0 sum",
        },
        OptionInfo {
            name: "flag_below",
            range: "[0, 1)",
            meaning: "groups with final p below this bound are gross errors",
        },
        OptionInfo {
            name: "convergence_ratio",
            range: "> 0",
            meaning: "converged when the largest correction is below this fraction of the length scale",
        },
        OptionInfo {
            name: "function_tolerance",
            range: "[0, 1)",
            meaning: "also converged when a step lowers the weighted sum of squares by less (0: off)",
        },
        OptionInfo {
            name: "reweighting_tolerance",
            range: "[0, 1)",
            meaning: "reweighting steps solved by CG to this relative residual (0: exact)",
        },
        OptionInfo {
            name: "lp_norm",
            range: "> 0",
            meaning: "norm b of the Lp method",
        },
        OptionInfo {
            name: "huber_k",
            range: "> 0",
            meaning: "Huber's constant k on u",
        },
        OptionInfo {
            name: "tukey_c",
            range: "> 0",
            meaning: "Tukey's biweight constant c on u",
        },
        OptionInfo {
            name: "cauchy_c",
            range: "> 0",
            meaning: "the Cauchy constant c on u",
        },
        OptionInfo {
            name: "igg3_k0",
            range: "> 0, < igg3_k1",
            meaning: "IGG-III: end of the full-weight segment",
        },
        OptionInfo {
            name: "igg3_k1",
            range: "> igg3_k0",
            meaning: "IGG-III: start of the rejection segment",
        },
        OptionInfo {
            name: "l1_floor",
            range: "> 0",
            meaning: "L1: floor on u in the weight 1 / max(u, floor)",
        },
        OptionInfo {
            name: "flag_u_above",
            range: "> 0",
            meaning: "Huber, Cauchy, L1: final |u| above this value is a gross error",
        },
        OptionInfo {
            name: "redundancy_floor",
            range: "(0, 1]",
            meaning: "lower bound of a group's mean redundancy number (snooping)",
        },
        OptionInfo {
            name: "testable_share",
            range: "(0, 1]",
            meaning: "danish_redundancy: share of its least-squares redundancy a component keeps to be tested",
        },
        OptionInfo {
            name: "snooping_critical",
            range: "> 0",
            meaning: "snooping: critical value of the w-test",
        },
        OptionInfo {
            name: "snooping_max_rounds",
            range: "whole >= 1",
            meaning: "snooping: most rounds (one group removed per round)",
        },
        OptionInfo {
            name: "linear_solver",
            range: "auto | dense | sparse | iterative",
            meaning: "linear solver of the reduced system",
        },
        OptionInfo {
            name: "cg_tolerance",
            range: "[0, 1)",
            meaning: "relative residual at which conjugate gradients stop",
        },
        OptionInfo {
            name: "cg_max_iterations",
            range: "whole >= 1",
            meaning: "iteration limit of conjugate gradients per solve",
        },
        OptionInfo {
            name: "max_damping_retries",
            range: "whole >= 0",
            meaning: "Levenberg-Marquardt retries of a step that raised the sum of squares",
        },
        OptionInfo {
            name: "precision",
            range: "true | false",
            meaning: "also compute standard deviations, redundancy numbers and reliability",
        },
        OptionInfo {
            name: "precision_method",
            range: "auto | exact | approximate",
            meaning: "how the precision is computed",
        },
        OptionInfo {
            name: "precision_sample",
            range: "whole >= 0",
            meaning: "approximate precision: groups sampled to measure its error (0: none)",
        },
        OptionInfo {
            name: "intrinsics",
            range: "none | focal_and_distortion | all",
            meaning: "COLMAP models: which intrinsics to estimate",
        },
        OptionInfo {
            name: "datum",
            range: "control | free",
            meaning: "projects: the datum",
        },
        OptionInfo {
            name: "sigma0_floor",
            range: "[0, 1)",
            meaning: "sigma0 in the standardized residuals is at least this fraction of sigma_ref",
        },
];

impl Options {
    /// (name, default as `--set` takes it, range, meaning) of every option, in the order of
    /// [`Options::NAMES`].
    pub fn table() -> Vec<(&'static str, String, &'static str, &'static str)> {
        let defaults = serde_json::to_value(Options::default()).unwrap_or_default();
        OPTION_TABLE
            .iter()
            .map(|o| {
                let default = match &defaults[o.name] {
                    serde_json::Value::String(s) => s.clone(),
                    other => other.to_string(),
                };
                (o.name, default, o.range, o.meaning)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_option_has_one_row_and_every_row_an_option() {
        let rows: Vec<&str> = OPTION_TABLE.iter().map(|o| o.name).collect();
        assert_eq!(rows, Options::NAMES.to_vec());
        for row in Options::table() {
            assert!(
                !row.1.is_empty() && row.1 != "null",
                "{}: no default",
                row.0
            );
            let mut o = Options::default();
            o.set(row.0, &row.1).unwrap();
            assert!(!row.2.is_empty() && !row.3.is_empty(), "{}", row.0);
        }
        assert_eq!(Options::table()[0].1, "danish");
    }

    #[test]
    fn every_name_can_be_set() {
        let defaults = Options::default();
        let json = serde_json::to_value(&defaults).unwrap();
        for name in Options::NAMES {
            let value = match &json[name] {
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            let mut o = Options::default();
            o.set(name, &value)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(o, defaults, "{name}");
        }
        assert_eq!(json.as_object().unwrap().len(), Options::NAMES.len());
    }

    #[test]
    fn bad_values_are_refused() {
        let mut o = Options::default();
        assert!(o
            .set("method", "tuckey")
            .unwrap_err()
            .contains("unknown method"));
        assert!(o.set("soft_a", "x").is_err());
        assert!(o.set("ls_iterations", "2.5").is_err());
        o.set("ls_iterations", "3.0").unwrap();
        o.set("flag_below", "2").unwrap();
        assert!(o.validate().is_err());
        let mut o = Options::default();
        o.set("igg3_k0", "3.5").unwrap();
        assert!(o.validate().unwrap_err().contains("igg3_k0"));
        let mut o = Options::default();
        o.set("redundancy_floor", "0").unwrap();
        assert!(o.validate().unwrap_err().contains("redundancy_floor"));
        let mut o = Options::default();
        o.set("tukey_c", "-1").unwrap();
        assert!(o.validate().unwrap_err().contains("tukey_c"));
        for m in Method::ALL {
            let mut o = Options::default();
            o.set("method", m.name()).unwrap();
            assert_eq!(o.method, m);
            o.validate().unwrap();
        }
        let err = o.set("precision_method", "fast").unwrap_err();
        assert!(
            err.contains("precision_method") && err.contains("exact, approximate or auto"),
            "{err}"
        );
        assert!(o.set("precision_sample", "-1").is_err());
        assert!(o
            .set("no_such", "1")
            .unwrap_err()
            .contains("unknown option"));
    }
}
