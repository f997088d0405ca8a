//! Readers and writers: the photogrammetric project format, BAL files, COLMAP models and the
//! results folder (docs/format.md, docs/results.md).

mod bal;
mod bz2;
mod colmap;
mod project;
mod results;
mod table;

pub use bal::{bal_options, bal_text, read_bal, write_bal, BalProblem};
pub use colmap::{
    colmap_binary, colmap_options, colmap_text, read_colmap, write_colmap, ColmapCamera,
    ColmapFormat, ColmapImage, ColmapModel, ColmapObservation, ColmapPoint2D, ColmapPoint3D,
};
pub use project::{read_project, read_project_files, AngleUnit, Project};
pub use results::{
    check_export_path, check_results_folder, write_results, ResultsContext, RESULT_FILES,
};
pub(crate) use results::{check_target, write_target};
pub use table::InputError;
pub(crate) use table::Table;
