//! Weight functions and the reweighting schedule (SPEC.md), generic over the adjustment model.

mod options;
mod schedule;
mod weight;

pub use options::{LinearSolver, Method, Options};
pub use schedule::{
    run_schedule, Adjustment, GroupInfo, GroupKind, Model, ModelFailure, Phase, Status, StepReport,
    TraceEntry,
};
pub use weight::{lp_weight, WeightFunction};
