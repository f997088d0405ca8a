//! Python bindings of krarup-core: conversions only; the numbers live in the core.

mod errors;

use std::path::PathBuf;

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use krarup_core::io::ResultsContext;
use krarup_core::{Error, Options};

/// A project read from disk.
#[pyclass(module = "krarup._krarup", name = "Project", frozen)]
struct PyProject {
    inner: krarup_core::Project,
}

#[pymethods]
impl PyProject {
    /// Free-text name of the project.
    #[getter]
    fn name(&self) -> String {
        self.inner.name.clone()
    }
    /// The project.toml that was read.
    #[getter]
    fn path(&self) -> String {
        self.inner.path.display().to_string()
    }
    /// Image unit.
    #[getter]
    fn image_unit(&self) -> String {
        self.inner.image_unit.clone()
    }
    /// Angle unit.
    #[getter]
    fn angle_unit(&self) -> &'static str {
        self.inner.angle_unit.name()
    }
    /// Warnings from reading.
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.inner.warnings.clone()
    }
    /// Counts of images, points, image observations and control points.
    #[getter]
    fn counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let b = &self.inner.block;
        let d = PyDict::new(py);
        d.set_item("images", b.images.len())?;
        d.set_item("points", b.rays().iter().filter(|&&r| r > 0).count())?;
        d.set_item("image_observations", b.observations.len())?;
        d.set_item("control", b.control.iter().filter(|c| !c.check).count())?;
        d.set_item("check", b.control.iter().filter(|c| c.check).count())?;
        Ok(d)
    }
    /// The options of project.toml `[adjustment]` over the defaults, as a dict.
    fn options<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        options_dict(py, &self.inner.options)
    }
    fn __repr__(&self) -> String {
        format!(
            "Project({:?}, {} images)",
            self.inner.name,
            self.inner.block.images.len()
        )
    }
}

fn options_dict<'py>(py: Python<'py>, options: &Options) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(options).unwrap_or_default();
    py.import("json")?.call_method1("loads", (text,))
}

/// The outcome of an adjustment.
#[pyclass(module = "krarup._krarup", name = "Result", frozen)]
struct PyResult_ {
    outcome: krarup_core::Outcome,
    angle_to_radians: f64,
    inputs: Vec<PathBuf>,
    extra: serde_json::Map<String, serde_json::Value>,
}

#[pymethods]
impl PyResult_ {
    /// `converged`, `not_converged`, or a failure kind.
    #[getter]
    fn status(&self) -> &'static str {
        self.outcome.adjustment.status.name()
    }
    /// What went wrong, for failures.
    #[getter]
    fn message(&self) -> Option<String> {
        self.outcome.adjustment.message.clone()
    }
    /// The method that ran.
    #[getter]
    fn method(&self) -> &'static str {
        self.outcome.adjustment.method.name()
    }
    /// sigma0 with the final weights.
    #[getter]
    fn sigma0(&self) -> f64 {
        self.outcome.adjustment.sigma0
    }
    /// Redundancy n' - u with the final weights.
    #[getter]
    fn redundancy(&self) -> i64 {
        self.outcome.adjustment.redundancy
    }
    /// The iteration trace: a list of dicts.
    #[getter]
    fn trace<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        for t in &self.outcome.adjustment.trace {
            list.append(trace_dict(py, t)?)?;
        }
        Ok(list)
    }
    /// Per observation group: kind, image, point (lists of str).
    #[getter]
    fn groups<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let b = &self.outcome.block;
        let n_obs = b.observations.len();
        let (mut kind, mut image, mut point) = (Vec::new(), Vec::new(), Vec::new());
        for o in &b.observations {
            kind.push("image");
            image.push(b.images[o.image.0 as usize].name.clone());
            point.push(b.points[o.point.0 as usize].name.clone());
        }
        for &(ci, z) in &self.outcome.control_groups {
            kind.push(if z { "control_z" } else { "control_xy" });
            image.push(String::new());
            point.push(b.points[b.control[ci].point.0 as usize].name.clone());
        }
        debug_assert_eq!(kind.len(), n_obs + self.outcome.control_groups.len());
        let d = PyDict::new(py);
        d.set_item("kind", kind)?;
        d.set_item("image", image)?;
        d.set_item("point", point)?;
        Ok(d)
    }
    /// Residual components per group, shape (groups, 2); NaN where a group has one component.
    #[getter]
    fn v<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let a = &self.outcome.adjustment;
        let mut flat = Vec::with_capacity(2 * a.p.len());
        for g in 0..a.p.len() {
            let c = &a.residuals[a.offsets[g]..a.offsets[g + 1]];
            flat.push(c[0]);
            flat.push(c.get(1).copied().unwrap_or(f64::NAN));
        }
        Ok(PyArray1::from_vec(py, flat)
            .reshape([a.p.len(), 2])?
            .into_any())
    }
    /// Group residuals r.
    #[getter]
    fn r<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.outcome.adjustment.r)
    }
    /// Standardized residuals u.
    #[getter]
    fn u<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.outcome.adjustment.u)
    }
    /// Final weights p.
    #[getter]
    fn p<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.outcome.adjustment.p)
    }
    /// Gross error flags.
    #[getter]
    fn gross<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.outcome.adjustment.gross)
    }
    /// The gross errors, largest u first: a list of dicts.
    #[getter]
    fn gross_errors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let groups = self.groups(py)?;
        let kind: Vec<String> = groups
            .get_item("kind")?
            .map(|x| x.extract())
            .transpose()?
            .unwrap_or_default();
        let image: Vec<String> = groups
            .get_item("image")?
            .map(|x| x.extract())
            .transpose()?
            .unwrap_or_default();
        let point: Vec<String> = groups
            .get_item("point")?
            .map(|x| x.extract())
            .transpose()?
            .unwrap_or_default();
        let a = &self.outcome.adjustment;
        let mut idx: Vec<usize> = (0..a.p.len()).filter(|&g| a.gross[g]).collect();
        idx.sort_by(|&x, &y| a.u[y].total_cmp(&a.u[x]));
        let list = PyList::empty(py);
        for g in idx {
            let d = PyDict::new(py);
            d.set_item("kind", &kind[g])?;
            d.set_item(
                "image",
                if image[g].is_empty() {
                    None
                } else {
                    Some(&image[g])
                },
            )?;
            d.set_item("point", &point[g])?;
            d.set_item("v", a.residuals[a.offsets[g]..a.offsets[g + 1]].to_vec())?;
            d.set_item("r", a.r[g])?;
            d.set_item("u", a.u[g])?;
            d.set_item("p", a.p[g])?;
            list.append(d)?;
        }
        Ok(list.into_any())
    }
    /// Names of the unresolved points.
    #[getter]
    fn unresolved(&self) -> Vec<String> {
        let a = &self.outcome.adjustment;
        let b = &self.outcome.block;
        (0..b.points.len())
            .filter(|&i| self.outcome.active[i] && !a.resolved[i])
            .map(|i| b.points[i].name.clone())
            .collect()
    }
    /// Adjusted orientations: dict with `image` (names) and `orientation` (n, 6): X0, Y0, Z0
    /// and omega, phi, kappa in the project's angle unit.
    #[getter]
    fn images<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let b = &self.outcome.block;
        let k = self.angle_to_radians;
        let flat: Vec<f64> = b
            .images
            .iter()
            .flat_map(|im| {
                let o = im.orientation;
                [o[0], o[1], o[2], o[3] / k, o[4] / k, o[5] / k]
            })
            .collect();
        let d = PyDict::new(py);
        d.set_item(
            "image",
            b.images
                .iter()
                .map(|im| im.name.clone())
                .collect::<Vec<_>>(),
        )?;
        d.set_item(
            "orientation",
            PyArray1::from_vec(py, flat).reshape([b.images.len(), 6])?,
        )?;
        Ok(d)
    }
    /// Adjusted object points: dict with `point`, `xyz` (n, 3), `rays`, `resolved`.
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let b = &self.outcome.block;
        let idx: Vec<usize> = (0..b.points.len())
            .filter(|&i| self.outcome.active[i])
            .collect();
        let flat: Vec<f64> = idx.iter().flat_map(|&i| b.points[i].xyz).collect();
        let d = PyDict::new(py);
        d.set_item(
            "point",
            idx.iter()
                .map(|&i| b.points[i].name.clone())
                .collect::<Vec<_>>(),
        )?;
        d.set_item("xyz", PyArray1::from_vec(py, flat).reshape([idx.len(), 3])?)?;
        d.set_item(
            "rays",
            PyArray1::from_vec(
                py,
                idx.iter().map(|&i| self.outcome.rays[i] as u64).collect(),
            ),
        )?;
        d.set_item(
            "resolved",
            PyArray1::from_vec(
                py,
                idx.iter()
                    .map(|&i| self.outcome.adjustment.resolved[i])
                    .collect(),
            ),
        )?;
        Ok(d)
    }
    /// Seconds per part of the solver and the number of solves.
    #[getter]
    fn timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = self.outcome.timings;
        let d = PyDict::new(py);
        d.set_item("evaluation", t.evaluation)?;
        d.set_item("schur", t.schur)?;
        d.set_item("factorization", t.factorization)?;
        d.set_item("solves", t.solves)?;
        d.set_item("sparse", self.outcome.sparse)?;
        Ok(d)
    }
    /// The length the convergence rule used.
    #[getter]
    fn length_scale(&self) -> f64 {
        self.outcome.length_scale
    }
    /// The options of the run, as a dict.
    #[getter]
    fn options<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        options_dict(py, &self.outcome.options)
    }
    /// Write the results folder; returns the paths written.
    fn write(&self, py: Python<'_>, out: PathBuf) -> PyResult<Vec<String>> {
        let ctx = ResultsContext {
            angle_to_radians: self.angle_to_radians,
            inputs: &self.inputs,
            extra: self.extra.clone(),
        };
        let written = py
            .detach(|| krarup_core::write_results(&out, &self.outcome, &ctx))
            .map_err(|m| errors::to_py(Error::Output(m)))?;
        Ok(written.iter().map(|p| p.display().to_string()).collect())
    }
    fn __repr__(&self) -> String {
        let a = &self.outcome.adjustment;
        format!(
            "Result(status={:?}, method={:?}, sigma0={}, gross_errors={})",
            a.status.name(),
            a.method.name(),
            a.sigma0,
            a.gross.iter().filter(|&&g| g).count()
        )
    }
}

fn trace_dict<'py>(py: Python<'py>, t: &krarup_core::TraceEntry) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("phase", t.phase.name())?;
    d.set_item("iteration", t.iteration)?;
    d.set_item("sigma0", t.sigma0)?;
    d.set_item("reduced", t.reduced)?;
    d.set_item("rejected", t.rejected)?;
    d.set_item("max_correction", t.max_correction)?;
    d.set_item("damped", t.damped)?;
    Ok(d)
}

/// Read a project (a folder holding project.toml, or the file itself).
#[pyfunction]
fn read_project(py: Python<'_>, path: PathBuf) -> PyResult<PyProject> {
    let inner = py
        .detach(|| krarup_core::read_project(&path))
        .map_err(errors::to_py)?;
    Ok(PyProject { inner })
}

/// The default options, as a dict.
#[pyfunction]
fn default_options(py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
    options_dict(py, &Options::default())
}

/// Adjust a project. `settings` maps option names to values (strings or numbers) applied over
/// the project's options; `progress` is called with a dict after every iteration.
#[pyfunction]
#[pyo3(signature = (project, settings=None, threads=None, progress=None))]
fn adjust(
    py: Python<'_>,
    project: &PyProject,
    settings: Option<Vec<(String, String)>>,
    threads: Option<usize>,
    progress: Option<Py<PyAny>>,
) -> PyResult<PyResult_> {
    let mut options = project.inner.options.clone();
    for (name, value) in settings.unwrap_or_default() {
        options
            .set(&name, &value)
            .map_err(errors::OptionsError::new_err)?;
    }
    let threads = threads.unwrap_or(0);
    let pool = rayon_pool(threads)?;
    let block = project.inner.block.clone();
    let mut callback_error: Option<PyErr> = None;
    let outcome = py.detach(|| {
        pool.install(|| {
            let mut observer = |t: &krarup_core::TraceEntry| {
                if let Some(cb) = &progress {
                    Python::attach(|py| {
                        if callback_error.is_none() {
                            if let Err(e) = trace_dict(py, t).and_then(|d| cb.call1(py, (d,))) {
                                callback_error = Some(e);
                            }
                        }
                    });
                }
            };
            krarup_core::adjust(block, &options, &mut observer)
        })
    });
    if let Some(e) = callback_error {
        return Err(e);
    }
    let outcome = outcome.map_err(|e| errors::to_py(Error::Block(e)))?;
    let mut extra = serde_json::Map::new();
    extra.insert("project".into(), serde_json::json!(project.inner.name));
    extra.insert(
        "image_unit".into(),
        serde_json::json!(project.inner.image_unit),
    );
    extra.insert(
        "angle_unit".into(),
        serde_json::json!(project.inner.angle_unit.name()),
    );
    extra.insert("warnings".into(), serde_json::json!(project.inner.warnings));
    Ok(PyResult_ {
        outcome,
        angle_to_radians: project.inner.angle_unit.to_radians(),
        inputs: project.inner.inputs.clone(),
        extra,
    })
}

fn rayon_pool(threads: usize) -> PyResult<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| errors::KrarupError::new_err(format!("cannot start {threads} threads: {e}")))
}

/// The compiled core of krarup.
#[pymodule]
fn _krarup(m: &Bound<'_, PyModule>) -> PyResult<()> {
    errors::register(m)?;
    m.add_class::<PyProject>()?;
    m.add_class::<PyResult_>()?;
    m.add_function(wrap_pyfunction!(read_project, m)?)?;
    m.add_function(wrap_pyfunction!(adjust, m)?)?;
    m.add_function(wrap_pyfunction!(default_options, m)?)?;
    m.add("OPTION_NAMES", Options::NAMES.to_vec())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
