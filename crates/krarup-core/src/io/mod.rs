//! Readers and writers: the photogrammetric project format and the results folder (FORMAT.md).

mod bal;
mod project;
mod results;
mod table;

pub use bal::{bal_options, bal_text, read_bal, write_bal, BalProblem};
pub use project::{read_project, AngleUnit, Project};
pub use results::{write_results, ResultsContext};
pub use table::InputError;
