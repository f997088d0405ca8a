//! The one place where core errors become Python exceptions.

use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use std::panic::{catch_unwind, AssertUnwindSafe};

create_exception!(
    krarup,
    KrarupError,
    PyException,
    "Base class of krarup's errors."
);
create_exception!(
    krarup,
    InputError,
    KrarupError,
    "Bad input: the message names file, line and field."
);
create_exception!(
    krarup,
    GeometryError,
    KrarupError,
    "A block that cannot be adjusted as it is (no datum, undetermined points)."
);
create_exception!(
    krarup,
    OptionsError,
    KrarupError,
    "An unknown option or a value it cannot take."
);
create_exception!(
    krarup,
    NetworkError,
    KrarupError,
    "A network that cannot be set up: shapes, indices or sigmas that do not fit together."
);
create_exception!(
    krarup,
    OutputError,
    KrarupError,
    "The results could not be written."
);
create_exception!(
    krarup,
    InternalError,
    KrarupError,
    "A bug in krarup: the core stopped on a broken invariant. Please report it with the input."
);

/// Run core work with the interpreter released, turning a panic into an `InternalError` so
/// that nothing unwinds across the Python boundary.
pub fn detached<T: Send>(py: Python<'_>, work: impl FnOnce() -> T + Send) -> PyResult<T> {
    py.detach(|| guarded(work))
}

/// Run core work that calls back into Python (so keeps the interpreter), turning a panic
/// into an `InternalError`.
pub fn guarded<T>(work: impl FnOnce() -> T) -> PyResult<T> {
    catch_unwind(AssertUnwindSafe(work)).map_err(|payload| {
        let what = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".to_string());
        InternalError::new_err(format!(
            "internal error in krarup's core ({what}); this is a bug, please report it with the input"
        ))
    })
}

/// Convert a core error into the matching Python exception.
pub fn to_py(err: krarup_core::Error) -> PyErr {
    match err {
        krarup_core::Error::Input(e) => {
            let py_err = InputError::new_err(e.to_string());
            Python::attach(|py| {
                let value = py_err.value(py);
                let _ = value.setattr("file", e.file.display().to_string());
                let _ = value.setattr("line", e.line);
                let _ = value.setattr("field", e.field.clone());
            });
            py_err
        }
        krarup_core::Error::Block(krarup_core::BlockError::Options(m)) => OptionsError::new_err(m),
        e @ (krarup_core::Error::Block(_) | krarup_core::Error::Geometry { .. }) => {
            GeometryError::new_err(e.to_string())
        }
        krarup_core::Error::Output(m) => OutputError::new_err(m),
        krarup_core::Error::Network(e) => NetworkError::new_err(e.to_string()),
        krarup_core::Error::Orientation(m) => GeometryError::new_err(m),
    }
}

/// Register the exceptions in the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("KrarupError", py.get_type::<KrarupError>())?;
    m.add("InputError", py.get_type::<InputError>())?;
    m.add("GeometryError", py.get_type::<GeometryError>())?;
    m.add("OptionsError", py.get_type::<OptionsError>())?;
    m.add("OutputError", py.get_type::<OutputError>())?;
    m.add("NetworkError", py.get_type::<NetworkError>())?;
    m.add("InternalError", py.get_type::<InternalError>())?;
    Ok(())
}
