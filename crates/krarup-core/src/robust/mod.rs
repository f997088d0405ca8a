//! Weight functions and the reweighting schedule (docs/method.md), generic over the adjustment model.

mod options;
mod reliability;
mod schedule;
mod weight;

pub use options::{
    DatumChoice, IntrinsicsChoice, LinearSolver, Method, Options, PrecisionMethod,
    EXACT_PRECISION_LIMIT,
};
pub use reliability::{reliability, ErrorSummary, GroupReliability, DELTA0, W_CRITICAL};
pub use schedule::{
    run_schedule, Adjustment, GroupInfo, GroupKind, Model, ModelFailure, Phase, Status, StepReport,
    TraceEntry,
};
pub use weight::{lp_weight, WeightFunction};
