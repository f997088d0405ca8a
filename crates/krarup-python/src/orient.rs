//! Bindings of the orientations: absolute, relative, resection.

use std::ops::ControlFlow;
use std::path::PathBuf;

use pyo3::prelude::*;

use krarup_core::io::AngleUnit;
use krarup_core::{Error, Options};

use crate::errors;
use crate::network::{options_from, PyNetworkResult};

fn angle_unit(name: &str) -> PyResult<AngleUnit> {
    match name {
        "gon" => Ok(AngleUnit::Gon),
        "deg" => Ok(AngleUnit::Deg),
        "rad" => Ok(AngleUnit::Rad),
        other => Err(errors::OptionsError::new_err(format!(
            "unknown angle unit '{other}' (expected gon, deg or rad)"
        ))),
    }
}

/// Absolute orientation of MODEL.csv (point,X,Y,Z) to control.csv (docs/format.md): the
/// 7-parameter similarity. `sigma_xy` / `sigma_z` serve when control.csv lacks the columns.
#[pyfunction]
#[pyo3(signature = (model, control, sigma_xy=None, sigma_z=None, angle_unit="gon", settings=None))]
pub fn orient_absolute(
    py: Python<'_>,
    model: PathBuf,
    control: PathBuf,
    sigma_xy: Option<f64>,
    sigma_z: Option<f64>,
    angle_unit: &str,
    settings: Option<Vec<(String, String)>>,
) -> PyResult<PyNetworkResult> {
    let unit = self::angle_unit(angle_unit)?;
    let options = options_from(&Options::default(), settings)?;
    let o = errors::detached(py, || {
        krarup_core::orient::orient_absolute_files(
            &model,
            &control,
            sigma_xy,
            sigma_z,
            unit,
            &options,
            &mut |_| ControlFlow::Continue(()),
        )
    })?
    .map_err(errors::to_py)?;
    Ok(PyNetworkResult { inner: o })
}

fn project_and_options(
    path: &std::path::Path,
    settings: Option<Vec<(String, String)>>,
) -> PyResult<(krarup_core::Project, Options)> {
    let project =
        krarup_core::io::read_project_files(path).map_err(|e| errors::to_py(Error::Input(e)))?;
    let options = options_from(&project.options, settings)?;
    Ok((project, options))
}

/// Dependent relative orientation of images `first` and `second` of a project.
#[pyfunction]
#[pyo3(signature = (project, first, second, settings=None))]
pub fn orient_relative(
    py: Python<'_>,
    project: PathBuf,
    first: String,
    second: String,
    settings: Option<Vec<(String, String)>>,
) -> PyResult<PyNetworkResult> {
    let (p, options) = project_and_options(&project, settings)?;
    let o = errors::detached(py, || {
        krarup_core::orient::orient_relative(&p, &first, &second, &options, &mut |_| {
            ControlFlow::Continue(())
        })
    })?
    .map_err(errors::to_py)?;
    Ok(PyNetworkResult { inner: o })
}

/// Resection of one image of a project from its control points.
#[pyfunction]
#[pyo3(signature = (project, image, settings=None))]
pub fn orient_resection(
    py: Python<'_>,
    project: PathBuf,
    image: String,
    settings: Option<Vec<(String, String)>>,
) -> PyResult<PyNetworkResult> {
    let (p, options) = project_and_options(&project, settings)?;
    let o = errors::detached(py, || {
        krarup_core::orient::orient_resection(&p, &image, &options, &mut |_| {
            ControlFlow::Continue(())
        })
    })?
    .map_err(errors::to_py)?;
    Ok(PyNetworkResult { inner: o })
}
