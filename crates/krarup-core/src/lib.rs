//! krarup: bundle adjustment with automatic gross error detection by the Danish method of
//! weight reduction (T. Krarup; J. Juhl). The method is described in
//! docs/method.md, the files in docs/format.md and docs/results.md, the layers in
//! docs/architecture.md.

pub mod geometry;
pub mod io;
pub mod network;
pub mod orient;
pub mod problem;
pub mod robust;
pub mod solve;

pub use io::{
    read_bal, read_colmap, read_project, write_results, BalProblem, ColmapModel, InputError,
    Project,
};
pub use problem::{Block, BlockError};
pub use robust::{Adjustment, Method, Options, Status, TraceEntry};
pub use solve::{adjust, adjust_bal, adjust_colmap, Outcome, Scene};

/// Every failure of the core, for the bindings to convert in one place.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Bad input: file, line and field named.
    #[error("{0}")]
    Input(#[from] InputError),
    /// A block that cannot be adjusted as it is (no datum, undetermined points).
    #[error("{0}")]
    Block(#[from] BlockError),
    /// The same, found while reading a project file.
    #[error("{}: {error}", file.display())]
    Geometry {
        /// The project file.
        file: std::path::PathBuf,
        /// What is wrong.
        error: BlockError,
    },
    /// A network that cannot be set up (shapes, sigmas, a failing residual function).
    #[error("{0}")]
    Network(#[from] network::NetworkError),
    /// Geometry that does not determine an orientation (too few or collinear points).
    #[error("{0}")]
    Orientation(String),
    /// Writing results failed.
    #[error("{0}")]
    Output(String),
}
