//! Bindings of the generic Gauss-Markov model and the result of networks and orientations.

use std::cell::RefCell;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::rc::Rc;

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use krarup_core::network::{adjust_network, LinearResiduals, NetworkGroup, Residuals};
use krarup_core::orient::{orientation_summary, write_orientation, Orientation};
use krarup_core::robust::GroupKind;
use krarup_core::{Error, Options};

use crate::errors;

/// The result of a network adjustment or an orientation.
#[pyclass(module = "krarup._krarup", name = "NetworkResult", frozen)]
pub struct PyNetworkResult {
    pub inner: Orientation,
}

#[pymethods]
impl PyNetworkResult {
    /// `network`, `absolute`, `relative` or `resection`.
    #[getter]
    fn kind(&self) -> &'static str {
        self.inner.kind
    }
    /// `converged`, `not_converged`, or a failure kind.
    #[getter]
    fn status(&self) -> &'static str {
        self.inner.network.adjustment.status.name()
    }
    /// What went wrong, for failures.
    #[getter]
    fn message(&self) -> Option<String> {
        self.inner.network.adjustment.message.clone()
    }
    /// The method that ran.
    #[getter]
    fn method(&self) -> &'static str {
        self.inner.network.adjustment.method.name()
    }
    /// sigma0 with the final weights.
    #[getter]
    fn sigma0(&self) -> f64 {
        self.inner.network.adjustment.sigma0
    }
    /// The a priori sigma of unit weight.
    #[getter]
    fn sigma_ref(&self) -> f64 {
        self.inner.network.sigma_ref
    }
    /// Redundancy n' - u with the final weights.
    #[getter]
    fn redundancy(&self) -> i64 {
        self.inner.network.adjustment.redundancy
    }
    /// The iteration trace: a list of dicts.
    #[getter]
    fn trace<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(&self.inner.network.adjustment.trace).unwrap_or_default();
        py.import("json")?.call_method1("loads", (text,))
    }
    /// Names of the unknowns.
    #[getter]
    fn names(&self) -> Vec<String> {
        self.inner.network.names.clone()
    }
    /// The adjusted unknowns (angles in radians).
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.x)
    }
    /// Standard deviations sigma0 * sqrt(Qxx_ii) of the unknowns (0 for fixed ones).
    #[getter]
    fn sd_x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.sd_x)
    }
    /// Which unknowns were held fixed.
    #[getter]
    fn fixed<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.network.fixed)
    }
    /// The parameters in output units (orientation angles in the angle unit): name to a dict
    /// with value, sd and fixed.
    #[getter]
    fn parameters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for p in &self.inner.parameters {
            let e = PyDict::new(py);
            e.set_item("value", p.value)?;
            e.set_item("sd", p.sd)?;
            e.set_item("fixed", p.fixed)?;
            d.set_item(&p.name, e)?;
        }
        Ok(d)
    }
    /// Residual components per group, shape (groups, 3); NaN beyond a group's components.
    #[getter]
    fn v<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let a = &self.inner.network.adjustment;
        Ok(PyArray1::from_vec(py, a.residual_table(3))
            .reshape([a.p.len(), 3])?
            .into_any())
    }
    /// Group residuals r.
    #[getter]
    fn r<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.adjustment.r)
    }
    /// Standardized residuals u.
    #[getter]
    fn u<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.adjustment.u)
    }
    /// Final weights p.
    #[getter]
    fn p<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.adjustment.p)
    }
    /// Gross error flags.
    #[getter]
    fn gross<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.network.adjustment.gross)
    }
    /// Redundancy numbers per group (diagonal of Qvv P summed over its components).
    #[getter]
    fn redundancy_numbers<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.redundancy_numbers)
    }
    /// Group labels (point names for orientations).
    #[getter]
    fn labels(&self) -> Vec<String> {
        self.inner.network.labels.clone()
    }
    /// Group kinds (control_xy, control_z, image, y_parallax, other).
    #[getter]
    fn kinds(&self) -> Vec<&'static str> {
        self.inner.group_kinds.clone()
    }
    /// The gross errors, largest u first: a list of dicts (kind, label, v, r, u, p).
    #[getter]
    fn gross_errors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let a = &self.inner.network.adjustment;
        let mut idx: Vec<usize> = (0..a.p.len()).filter(|&g| a.gross[g]).collect();
        idx.sort_by(|&x, &y| a.u[y].total_cmp(&a.u[x]));
        let list = PyList::empty(py);
        for g in idx {
            let d = PyDict::new(py);
            d.set_item("group", g)?;
            d.set_item("kind", self.inner.group_kinds[g])?;
            d.set_item("label", &self.inner.network.labels[g])?;
            d.set_item("v", self.inner.v(g).to_vec())?;
            d.set_item("r", a.r[g])?;
            d.set_item("u", a.u[g])?;
            d.set_item("p", a.p[g])?;
            list.append(d)?;
        }
        Ok(list)
    }
    /// Points with coordinates: dict with `point` and `xyz` (n, 3) (absolute: the model
    /// points in the ground frame; relative: model coordinates; otherwise empty).
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let pts = &self.inner.points;
        let flat: Vec<f64> = pts.iter().flat_map(|p| p.1).collect();
        let d = PyDict::new(py);
        d.set_item("point", pts.iter().map(|p| p.0.clone()).collect::<Vec<_>>())?;
        d.set_item("xyz", PyArray1::from_vec(py, flat).reshape([pts.len(), 3])?)?;
        Ok(d)
    }
    /// summary.json as a dict.
    #[getter]
    fn summary<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = orientation_summary(&self.inner).to_string();
        py.import("json")?.call_method1("loads", (text,))
    }
    /// Write the results folder (whole or not at all); returns the paths written.
    fn write(&self, py: Python<'_>, path: PathBuf) -> PyResult<Vec<String>> {
        let written = errors::detached(py, || write_orientation(&path, &self.inner, "path"))?
            .map_err(|m| errors::to_py(Error::Output(m)))?;
        Ok(written.iter().map(|p| p.display().to_string()).collect())
    }
    fn __repr__(&self) -> String {
        let a = &self.inner.network.adjustment;
        format!(
            "NetworkResult(kind={:?}, status={:?}, sigma0={}, gross_errors={})",
            self.inner.kind,
            a.status.name(),
            a.sigma0,
            a.gross.iter().filter(|&&g| g).count()
        )
    }
}

pub fn options_from(base: &Options, settings: Option<Vec<(String, String)>>) -> PyResult<Options> {
    let mut options = base.clone();
    for (name, value) in settings.unwrap_or_default() {
        options
            .set(&name, &value)
            .map_err(errors::OptionsError::new_err)?;
    }
    options.validate().map_err(errors::OptionsError::new_err)?;
    Ok(options)
}

/// The length the convergence rule divides by: a positive number.
fn check_length_scale(length_scale: f64) -> PyResult<()> {
    if length_scale.is_finite() && length_scale > 0.0 {
        Ok(())
    } else {
        Err(errors::NetworkError::new_err(format!(
            "length_scale must be a positive number, got {length_scale}"
        )))
    }
}

fn network_groups(
    components: &[usize],
    sigmas: &[f64],
    labels: Option<Vec<String>>,
) -> PyResult<Vec<NetworkGroup>> {
    if components.len() != sigmas.len() {
        return Err(errors::NetworkError::new_err(format!(
            "{} groups but {} sigmas",
            components.len(),
            sigmas.len()
        )));
    }
    let labels = labels.unwrap_or_else(|| (0..components.len()).map(|g| g.to_string()).collect());
    if labels.len() != components.len() {
        return Err(errors::NetworkError::new_err(format!(
            "{} groups but {} labels",
            components.len(),
            labels.len()
        )));
    }
    Ok(components
        .iter()
        .zip(sigmas)
        .zip(labels)
        .map(|((&c, &s), label)| NetworkGroup {
            kind: GroupKind::Other,
            components: c,
            sigma: s,
            label,
        })
        .collect())
}

/// A residual function written in Python: `f(x)` returns (v, rows, cols, values) with the
/// Jacobian dv/dx as triplets. Its exception is kept and raised after the run.
struct PyResiduals {
    f: Py<PyAny>,
    unknowns: usize,
    components: usize,
    error: Rc<RefCell<Option<PyErr>>>,
}

impl Residuals for PyResiduals {
    fn unknowns(&self) -> usize {
        self.unknowns
    }
    fn components(&self) -> usize {
        self.components
    }
    fn evaluate(
        &self,
        x: &[f64],
        v: &mut [f64],
        jacobian: Option<&mut Vec<(usize, usize, f64)>>,
    ) -> Result<(), String> {
        if self.error.borrow().is_some() {
            return Err("the residual function raised an exception".into());
        }
        let out = Python::attach(
            |py| -> PyResult<(Vec<f64>, Vec<usize>, Vec<usize>, Vec<f64>)> {
                let arg = PyArray1::from_slice(py, x);
                self.f.call1(py, (arg,))?.extract(py)
            },
        );
        let (values, rows, cols, jv) = match out {
            Ok(t) => t,
            Err(e) => {
                let message = e.to_string();
                *self.error.borrow_mut() = Some(e);
                return Err(message);
            }
        };
        if values.len() != v.len() || rows.len() != cols.len() || rows.len() != jv.len() {
            let e = errors::NetworkError::new_err(format!(
                "the residual function returned {} residuals (expected {}) and a Jacobian of \
                 {} rows, {} columns and {} values",
                values.len(),
                v.len(),
                rows.len(),
                cols.len(),
                jv.len()
            ));
            let message = e.to_string();
            *self.error.borrow_mut() = Some(e);
            return Err(message);
        }
        v.copy_from_slice(&values);
        if let Some(j) = jacobian {
            j.extend(
                rows.into_iter()
                    .zip(cols)
                    .zip(jv)
                    .map(|((r, c), a)| (r, c, a)),
            );
        }
        Ok(())
    }
}

/// Adjust a linear Gauss-Markov model v = l - A x with A given as triplets.
#[pyfunction]
#[pyo3(signature = (rows, cols, values, unknowns, observed, components, sigmas, fixed, x0, names, labels=None, sigma_ref=None, length_scale=1.0, settings=None))]
#[allow(clippy::too_many_arguments)]
pub fn adjust_linear(
    py: Python<'_>,
    rows: Vec<usize>,
    cols: Vec<usize>,
    values: Vec<f64>,
    unknowns: usize,
    observed: Vec<f64>,
    components: Vec<usize>,
    sigmas: Vec<f64>,
    fixed: Vec<bool>,
    x0: Vec<f64>,
    names: Vec<String>,
    labels: Option<Vec<String>>,
    sigma_ref: Option<f64>,
    length_scale: f64,
    settings: Option<Vec<(String, String)>>,
) -> PyResult<PyNetworkResult> {
    let options = options_from(&Options::default(), settings)?;
    if rows.len() != cols.len() || rows.len() != values.len() {
        return Err(errors::NetworkError::new_err(
            "rows, cols and values of the design matrix differ in length",
        ));
    }
    check_length_scale(length_scale)?;
    if let Some(c) = cols.iter().find(|&&c| c >= unknowns) {
        return Err(errors::NetworkError::new_err(format!(
            "design matrix column {c} is outside the {unknowns} unknowns"
        )));
    }
    if let Some(r) = rows.iter().find(|&&r| r >= observed.len()) {
        return Err(errors::NetworkError::new_err(format!(
            "design matrix row {r} is outside the {} observations",
            observed.len()
        )));
    }
    let groups = network_groups(&components, &sigmas, labels)?;
    let residuals = LinearResiduals {
        unknowns,
        design: rows
            .into_iter()
            .zip(cols)
            .zip(values)
            .map(|((r, c), v)| (r, c, v))
            .collect(),
        observed,
    };
    let out = errors::detached(py, || {
        adjust_network(
            residuals,
            x0,
            &fixed,
            names,
            &groups,
            sigma_ref,
            length_scale,
            &options,
            &mut |_| ControlFlow::Continue(()),
        )
    })?
    .map_err(|e| errors::to_py(Error::Network(e)))?;
    Ok(PyNetworkResult {
        inner: Orientation::from_network(out),
    })
}

/// Adjust a nonlinear Gauss-Markov model: `f(x)` returns (v, rows, cols, values), the
/// residuals observed minus computed and their Jacobian dv/dx as triplets.
#[pyfunction]
#[pyo3(signature = (f, components_total, components, sigmas, fixed, x0, names, labels=None, sigma_ref=None, length_scale=1.0, settings=None))]
#[allow(clippy::too_many_arguments)]
pub fn adjust_nonlinear(
    f: Py<PyAny>,
    components_total: usize,
    components: Vec<usize>,
    sigmas: Vec<f64>,
    fixed: Vec<bool>,
    x0: Vec<f64>,
    names: Vec<String>,
    labels: Option<Vec<String>>,
    sigma_ref: Option<f64>,
    length_scale: f64,
    settings: Option<Vec<(String, String)>>,
) -> PyResult<PyNetworkResult> {
    let options = options_from(&Options::default(), settings)?;
    check_length_scale(length_scale)?;
    let groups = network_groups(&components, &sigmas, labels)?;
    let error = Rc::new(RefCell::new(None));
    let residuals = PyResiduals {
        f,
        unknowns: x0.len(),
        components: components_total,
        error: Rc::clone(&error),
    };
    let model = errors::guarded(|| {
        krarup_core::network::NetworkModel::new(
            residuals,
            x0,
            &fixed,
            names,
            &groups,
            sigma_ref,
            length_scale,
            &options,
        )
    })?;
    if let Some(e) = error.borrow_mut().take() {
        return Err(e);
    }
    let model = model.map_err(|e| errors::to_py(Error::Network(e)))?;
    let out = errors::guarded(|| {
        krarup_core::network::adjust_model(model, &groups, &fixed, &options, &mut |_| {
            ControlFlow::Continue(())
        })
    })?;
    if let Some(e) = error.borrow_mut().take() {
        return Err(e);
    }
    Ok(PyNetworkResult {
        inner: Orientation::from_network(out),
    })
}
