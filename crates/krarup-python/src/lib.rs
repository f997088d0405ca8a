//! Python bindings of krarup-core: conversions only; the numbers live in the core.

mod errors;
mod network;
mod orient;

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use krarup_core::io::ResultsContext;
use krarup_core::{Error, Options};

/// What was read: a photogrammetric project, a BAL problem or a COLMAP model.
enum Input {
    Project(krarup_core::Project),
    Bal(krarup_core::BalProblem, Options),
    Colmap(krarup_core::ColmapModel, Options),
}

/// A project (or BAL problem, or COLMAP model) read from disk.
#[pyclass(module = "krarup._krarup", name = "Project", frozen)]
struct PyProject {
    inner: Input,
}

impl PyProject {
    fn project(&self) -> Option<&krarup_core::Project> {
        match &self.inner {
            Input::Project(p) => Some(p),
            Input::Bal(..) | Input::Colmap(..) => None,
        }
    }
    fn project_options(&self) -> &Options {
        match &self.inner {
            Input::Project(p) => &p.options,
            Input::Bal(_, o) | Input::Colmap(_, o) => o,
        }
    }
    fn inputs(&self) -> Vec<PathBuf> {
        match &self.inner {
            Input::Project(p) => p.inputs.clone(),
            Input::Bal(b, _) => vec![b.path.clone()],
            Input::Colmap(m, _) => m.files(),
        }
    }
}

#[pymethods]
impl PyProject {
    /// Free-text name of the project (BAL: the file name; COLMAP: the folder's name, with its
    /// parent's when it is a number, as in `sparse/0`).
    #[getter]
    fn name(&self) -> String {
        match &self.inner {
            Input::Project(p) => p.name.clone(),
            Input::Bal(b, _) => b
                .path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            Input::Colmap(m, _) => colmap_name(&m.folder),
        }
    }
    /// The file that was read (project.toml or the BAL file; COLMAP: the model's folder).
    #[getter]
    fn path(&self) -> String {
        match &self.inner {
            Input::Project(p) => p.path.display().to_string(),
            Input::Bal(b, _) => b.path.display().to_string(),
            Input::Colmap(m, _) => m.folder.display().to_string(),
        }
    }
    /// Every input file read (project.toml and the tables it names; the BAL file; COLMAP: the
    /// model's three files): the places no output may go.
    #[getter]
    fn files(&self) -> Vec<String> {
        self.inputs()
            .iter()
            .map(|p| p.display().to_string())
            .collect()
    }
    /// `project`, `bal` or `colmap`.
    #[getter]
    fn format(&self) -> &'static str {
        match &self.inner {
            Input::Project(_) => "project",
            Input::Bal(..) => "bal",
            Input::Colmap(..) => "colmap",
        }
    }
    /// Image unit.
    #[getter]
    fn image_unit(&self) -> String {
        self.project()
            .map(|p| p.image_unit.clone())
            .unwrap_or_else(|| "px".into())
    }
    /// Angle unit.
    #[getter]
    fn angle_unit(&self) -> &'static str {
        self.project().map(|p| p.angle_unit.name()).unwrap_or("rad")
    }
    /// Warnings from reading.
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.project()
            .map(|p| p.warnings.clone())
            .unwrap_or_default()
    }
    /// Counts of images, points, image observations and control points.
    #[getter]
    fn counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        match &self.inner {
            Input::Project(p) => {
                let b = &p.block;
                d.set_item("images", b.images.len())?;
                d.set_item("points", b.rays().iter().filter(|&&r| r > 0).count())?;
                d.set_item("image_observations", b.observations.len())?;
                d.set_item("control", b.control.iter().filter(|c| !c.check).count())?;
                d.set_item("check", b.control.iter().filter(|c| c.check).count())?;
            }
            Input::Bal(b, _) => {
                d.set_item("images", b.cameras.len())?;
                d.set_item("points", b.points.len())?;
                d.set_item("image_observations", b.observations.len())?;
                d.set_item("control", 0)?;
                d.set_item("check", 0)?;
            }
            Input::Colmap(m, _) => {
                d.set_item("images", m.images.len())?;
                d.set_item("points", m.points.len())?;
                d.set_item("image_observations", m.observations().len())?;
                d.set_item("control", 0)?;
                d.set_item("check", 0)?;
                d.set_item("cameras", m.cameras.len())?;
            }
        }
        Ok(d)
    }
    /// The options of project.toml `[adjustment]` over the defaults, as a dict.
    #[getter]
    fn options<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        options_dict(py, self.project_options())
    }
    fn __repr__(&self) -> String {
        format!("Project({:?}, {})", self.name(), self.format())
    }
}

/// `0` of `sparse/0` says little: name the model `sparse/0`.
fn colmap_name(folder: &std::path::Path) -> String {
    let name = |p: &std::path::Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let own = name(folder);
    match folder.parent() {
        Some(parent) if !own.is_empty() && own.chars().all(|c| c.is_ascii_digit()) => {
            let up = name(parent);
            if up.is_empty() {
                own
            } else {
                format!("{up}/{own}")
            }
        }
        _ => own,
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
        let (mut kind, mut image, mut point) = (Vec::new(), Vec::new(), Vec::new());
        for (k, i, p) in self.outcome.group_labels() {
            kind.push(k.name());
            image.push(i);
            point.push(p);
        }
        let d = PyDict::new(py);
        d.set_item("kind", kind)?;
        d.set_item("image", image)?;
        d.set_item("point", point)?;
        Ok(d)
    }
    /// Residual components per group, shape (groups, 2), or (groups, 3) when there are
    /// three-component groups (observed projection centres); NaN where a group has fewer.
    #[getter]
    fn v<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let a = &self.outcome.adjustment;
        let width = a.max_components().max(2);
        Ok(PyArray1::from_vec(py, a.residual_table(width))
            .reshape([a.p.len(), width])?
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
        let labels = self.outcome.group_labels();
        let a = &self.outcome.adjustment;
        let mut idx: Vec<usize> = (0..a.p.len()).filter(|&g| a.gross[g]).collect();
        idx.sort_by(|&x, &y| a.u[y].total_cmp(&a.u[x]));
        let list = PyList::empty(py);
        for g in idx {
            let (kind, image, point) = &labels[g];
            let d = PyDict::new(py);
            d.set_item("kind", kind.name())?;
            d.set_item("image", if image.is_empty() { None } else { Some(image) })?;
            d.set_item("point", point)?;
            d.set_item("v", a.v(g).to_vec())?;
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
        self.outcome
            .point_rows()
            .into_iter()
            .filter(|p| !p.3)
            .map(|p| p.0)
            .collect()
    }
    /// Adjusted image parameters: dict with `image` (names), `columns` (parameter names) and
    /// `orientation` (n, columns): X0, Y0, Z0 and omega, phi, kappa in the project's angle unit
    /// for projects; the nine BAL camera parameters for BAL problems; qw, qx, qy, qz, tx, ty, tz
    /// (as in images.txt) for COLMAP models.
    #[getter]
    fn images<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let rows = self.outcome.image_rows(self.angle_to_radians);
        let columns = self.outcome.image_columns();
        let flat: Vec<f64> = rows.iter().flat_map(|r| r.1.iter().copied()).collect();
        let d = PyDict::new(py);
        d.set_item(
            "image",
            rows.iter().map(|r| r.0.clone()).collect::<Vec<_>>(),
        )?;
        d.set_item("columns", columns.to_vec())?;
        d.set_item(
            "orientation",
            PyArray1::from_vec(py, flat).reshape([rows.len(), columns.len()])?,
        )?;
        if let Some(sd) = self.outcome.image_sd_rows(self.angle_to_radians) {
            let flat: Vec<f64> = sd
                .iter()
                .flat_map(|r| (0..columns.len()).map(|c| r.get(c).copied().unwrap_or(f64::NAN)))
                .collect();
            d.set_item(
                "sd",
                PyArray1::from_vec(py, flat).reshape([rows.len(), columns.len()])?,
            )?;
        }
        Ok(d)
    }
    /// Adjusted object points: dict with `point`, `xyz` (n, 3), `rays`, `resolved`.
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let rows = self.outcome.point_rows();
        let flat: Vec<f64> = rows.iter().flat_map(|r| r.1).collect();
        let d = PyDict::new(py);
        d.set_item(
            "point",
            rows.iter().map(|r| r.0.clone()).collect::<Vec<_>>(),
        )?;
        d.set_item(
            "xyz",
            PyArray1::from_vec(py, flat).reshape([rows.len(), 3])?,
        )?;
        d.set_item(
            "rays",
            PyArray1::from_vec(py, rows.iter().map(|r| r.2 as u64).collect()),
        )?;
        d.set_item(
            "resolved",
            PyArray1::from_vec(py, rows.iter().map(|r| r.3).collect()),
        )?;
        if let Some(sd) = self.outcome.point_sd_rows() {
            let flat: Vec<f64> = sd.iter().flatten().copied().collect();
            d.set_item("sd", PyArray1::from_vec(py, flat).reshape([rows.len(), 3])?)?;
        }
        Ok(d)
    }
    /// Estimated camera parameters (self-calibration): a list of dicts with `camera`,
    /// `parameter`, `value`, `sd`.
    #[getter]
    fn cameras<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        for e in &self.outcome.shared {
            let d = PyDict::new(py);
            d.set_item("camera", &e.camera)?;
            d.set_item("parameter", &e.parameter)?;
            d.set_item("value", e.value)?;
            d.set_item("sd", e.sd)?;
            list.append(d)?;
        }
        Ok(list)
    }
    /// How a free datum was defined (None: by the control).
    #[getter]
    fn datum(&self) -> Option<String> {
        self.outcome.datum.clone()
    }
    /// Warnings about the result (correlated camera parameters).
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.outcome.warnings.clone()
    }
    /// Precision and reliability (option `precision`): None when not asked for; otherwise a
    /// dict with `computed`, and either `message` or `method` (exact or approximate),
    /// `redundancy_sum`, `seconds`, per group `redundancy`, `w`, `tau`, `mdb`, `mdb_effect`,
    /// and for the approximation `approximation` (its sample and measured error).
    #[getter]
    fn precision<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(precision) = &self.outcome.precision else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        match precision {
            Err(m) => {
                d.set_item("computed", false)?;
                d.set_item("message", m)?;
            }
            Ok(p) => {
                d.set_item("computed", true)?;
                d.set_item("method", p.method.name())?;
                d.set_item("redundancy_sum", p.redundancy_sum)?;
                d.set_item("seconds", p.seconds)?;
                if let Some(a) = &p.approximation {
                    d.set_item("approximation", approximation_dict(py, a)?)?;
                }
                let column = |f: fn(&krarup_core::robust::GroupReliability) -> f64| {
                    PyArray1::from_vec(py, p.groups.iter().map(f).collect())
                };
                d.set_item("redundancy", column(|g| g.redundancy))?;
                d.set_item("w", column(|g| g.w))?;
                d.set_item("tau", column(|g| g.tau))?;
                d.set_item("mdb", column(|g| g.mdb))?;
                d.set_item("mdb_effect", column(|g| g.mdb_effect))?;
            }
        }
        Ok(Some(d))
    }
    /// 0.5 times the sum of squared image residuals over all image observations (image units).
    #[getter]
    fn cost(&self) -> f64 {
        self.outcome.image_cost(false)
    }
    /// The same over the image observations not flagged as gross errors.
    #[getter]
    fn cost_kept(&self) -> f64 {
        self.outcome.image_cost(true)
    }
    /// Reprojection RMS, sqrt(mean(v_x^2 + v_y^2)) over all image observations (image units;
    /// NaN without any).
    #[getter]
    fn rms(&self) -> f64 {
        self.outcome.image_rms(false)
    }
    /// The same over the image observations not flagged as gross errors.
    #[getter]
    fn rms_kept(&self) -> f64 {
        self.outcome.image_rms(true)
    }
    /// Write the adjusted input back in its own format (BAL: a BAL text file; COLMAP: the three
    /// files of the model, text or binary as read, into the folder `path`).
    fn export(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        let folder = match &self.outcome.scene {
            krarup_core::Scene::Bal(_) => Some(false),
            krarup_core::Scene::Colmap(_) => Some(true),
            krarup_core::Scene::Block(_) => None,
        };
        if folder.is_some() {
            krarup_core::io::check_export_path(&path, &self.inputs, None, folder, "path")
                .map_err(errors::OutputError::new_err)?;
        }
        match &self.outcome.scene {
            krarup_core::Scene::Bal(b) => {
                errors::detached(py, || krarup_core::io::write_bal(&path, b))?
                    .map_err(|m| errors::to_py(Error::Output(m)))
            }
            krarup_core::Scene::Colmap(m) => {
                errors::detached(py, || krarup_core::io::write_colmap(&path, m, m.format))?
                    .map(|_| ())
                    .map_err(|m| errors::to_py(Error::Output(m)))
            }
            krarup_core::Scene::Block(_) => Err(errors::OutputError::new_err(
                "export writes BAL and COLMAP models; a project's adjusted values are in the results folder",
            )),
        }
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
        d.set_item("cg_iterations", t.cg_iterations)?;
        d.set_item("redampings", t.redampings)?;
        d.set_item("inexact_steps", t.inexact_steps)?;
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
    /// Write the results folder `path`, whole or not at all (results.md); returns the paths
    /// written.
    fn write(&self, py: Python<'_>, path: PathBuf) -> PyResult<Vec<String>> {
        let ctx = ResultsContext {
            angle_to_radians: self.angle_to_radians,
            inputs: &self.inputs,
            extra: self.extra.clone(),
        };
        let written = errors::detached(py, || {
            krarup_core::write_results(&path, &self.outcome, &ctx, "path")
        })?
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

/// Check a results folder before any work (results.md): OutputError naming `argument` if
/// writing it would fail or replace what krarup did not write.
#[pyfunction]
fn _check_results_folder(path: PathBuf, inputs: Vec<PathBuf>, argument: &str) -> PyResult<()> {
    krarup_core::io::check_results_folder(&path, &inputs, argument)
        .map_err(errors::OutputError::new_err)
}

/// Check an export path before any work: OutputError naming `argument` if it is, holds or lies
/// in an input or in the results folder `results`; `folder`: a COLMAP (True) or BAL (False)
/// export, None when not known yet.
#[pyfunction]
#[pyo3(signature = (path, inputs, results, folder, argument))]
fn _check_export(
    path: PathBuf,
    inputs: Vec<PathBuf>,
    results: Option<PathBuf>,
    folder: Option<bool>,
    argument: &str,
) -> PyResult<()> {
    krarup_core::io::check_export_path(&path, &inputs, results.as_deref(), folder, argument)
        .map_err(errors::OutputError::new_err)
}

/// Read a project (a folder holding project.toml, or the file itself).
#[pyfunction]
fn read_project(py: Python<'_>, path: PathBuf) -> PyResult<PyProject> {
    let inner =
        errors::detached(py, || krarup_core::read_project(&path))?.map_err(errors::to_py)?;
    Ok(PyProject {
        inner: Input::Project(inner),
    })
}

/// Read a BAL problem (`.txt` or `.bz2`).
#[pyfunction]
fn read_bal(py: Python<'_>, path: PathBuf) -> PyResult<PyProject> {
    let bal = errors::detached(py, || krarup_core::read_bal(&path))?
        .map_err(|e| errors::to_py(Error::Input(e)))?;
    Ok(PyProject {
        inner: Input::Bal(bal, krarup_core::io::bal_options()),
    })
}

/// Read a COLMAP sparse model: a folder holding cameras, images and points3D (`.bin` or
/// `.txt`).
#[pyfunction]
fn read_colmap(py: Python<'_>, path: PathBuf) -> PyResult<PyProject> {
    let model = errors::detached(py, || krarup_core::read_colmap(&path))?
        .map_err(|e| errors::to_py(Error::Input(e)))?;
    Ok(PyProject {
        inner: Input::Colmap(model, krarup_core::io::colmap_options()),
    })
}

/// The default options, as a dict.
#[pyfunction]
fn default_options(py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
    options_dict(py, &Options::default())
}

/// Run `work` on a worker thread while this thread, Python's, waits and looks for signals:
/// Python runs its handlers (KeyboardInterrupt) only on the main thread. On a signal `work`'s
/// stop flag is set, and the handler's exception comes back with `work`'s result.
fn until_signal<T: Send>(work: impl FnOnce(&AtomicBool) -> T + Send) -> (T, Option<PyErr>) {
    let stop = AtomicBool::new(false);
    let mut signal_error = None;
    std::thread::scope(|scope| {
        let (done, finished) = mpsc::channel::<()>();
        let worker = scope.spawn(|| {
            let _done = done; // dropped when the work ends, however it ends
            work(&stop)
        });
        while let Err(mpsc::RecvTimeoutError::Timeout) =
            finished.recv_timeout(Duration::from_millis(20))
        {
            if let Err(e) = Python::attach(|py| py.check_signals()) {
                signal_error = Some(e);
                stop.store(true, Ordering::Relaxed);
                break;
            }
        }
        let result = worker
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        (result, signal_error)
    })
}

/// The adjustment of one input, with its errors located in its file or folder.
fn run_adjustment(
    input: &Input,
    options: &Options,
    observer: &mut dyn FnMut(&krarup_core::TraceEntry) -> ControlFlow<()>,
) -> Result<krarup_core::Outcome, Error> {
    match input {
        Input::Project(p) => {
            krarup_core::adjust(p.block.clone(), options, observer).map_err(Error::Block)
        }
        Input::Bal(b, _) => krarup_core::adjust_bal(b.clone(), options, 1.0, observer)
            .map_err(|e| located(&b.path, Error::Block(e))),
        Input::Colmap(m, _) => krarup_core::adjust_colmap(m.clone(), options, 1.0, observer)
            .map_err(|e| located(&m.folder, e)),
    }
}

/// Adjust a project. `settings` maps option names to values (strings or numbers) applied over
/// the project's options; `progress` is called with a dict after every iteration.
#[pyfunction]
#[pyo3(signature = (project, settings=None, threads=None, progress=None))]
fn adjust(
    py: Python<'_>,
    project: &PyProject,
    settings: Option<Vec<(String, String)>>,
    threads: Option<i64>,
    progress: Option<Py<PyAny>>,
) -> PyResult<PyResult_> {
    let mut options = project.project_options().clone();
    for (name, value) in settings.unwrap_or_default() {
        options
            .set(&name, &value)
            .map_err(errors::OptionsError::new_err)?;
    }
    options.validate().map_err(errors::OptionsError::new_err)?;
    let pool = rayon_pool(py, threads.unwrap_or(0))?;
    let mut callback_error: Option<PyErr> = None;
    let (outcome, signal_error) = errors::detached(py, || {
        until_signal(|stop| {
            pool.install(|| {
                let mut observer = |t: &krarup_core::TraceEntry| {
                    if let Some(cb) = &progress {
                        let called =
                            Python::attach(|py| trace_dict(py, t).and_then(|d| cb.call1(py, (d,))));
                        if let Err(e) = called {
                            callback_error = Some(e);
                            return ControlFlow::Break(());
                        }
                    }
                    if stop.load(Ordering::Relaxed) {
                        ControlFlow::Break(())
                    } else {
                        ControlFlow::Continue(())
                    }
                };
                run_adjustment(&project.inner, &options, &mut observer)
            })
        })
    })?;
    if let Some(e) = signal_error.or(callback_error) {
        return Err(e);
    }
    let outcome = outcome.map_err(errors::to_py)?;
    let mut extra = serde_json::Map::new();
    extra.insert("project".into(), serde_json::json!(project.name()));
    extra.insert("format".into(), serde_json::json!(project.format()));
    extra.insert("image_unit".into(), serde_json::json!(project.image_unit()));
    extra.insert("angle_unit".into(), serde_json::json!(project.angle_unit()));
    extra.insert("warnings".into(), serde_json::json!(project.warnings()));
    if let Input::Colmap(m, _) = &project.inner {
        extra.insert("colmap_format".into(), serde_json::json!(m.format.name()));
    }
    let angle_to_radians = project
        .project()
        .map(|p| p.angle_unit.to_radians())
        .unwrap_or(1.0);
    Ok(PyResult_ {
        outcome,
        angle_to_radians,
        inputs: project.inputs(),
        extra,
    })
}

/// More worker threads than this many per core only cost time: starting 100,000 threads
/// takes minutes and gains nothing.
const THREADS_PER_CORE: usize = 4;

/// The pool of `threads` workers: 0 means one per core; negative counts are refused, counts
/// above [`THREADS_PER_CORE`] per core are lowered to that bound with a warning.
fn rayon_pool(py: Python<'_>, threads: i64) -> PyResult<rayon::ThreadPool> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = match usize::try_from(threads) {
        Ok(0) => 0, // rayon's default: one per core (or RAYON_NUM_THREADS)
        Ok(t) if t > THREADS_PER_CORE * cores => {
            let bound = THREADS_PER_CORE * cores;
            let message = format!(
                "threads = {t} is more than {THREADS_PER_CORE} per core ({cores} cores): using {bound}"
            );
            py.import("warnings")?.call_method1(
                "warn",
                (message, py.get_type::<pyo3::exceptions::PyUserWarning>()),
            )?;
            bound
        }
        Ok(t) => t,
        Err(_) => {
            return Err(errors::OptionsError::new_err(format!(
                "threads must be a whole number >= 0 (0: one per core), got {threads}"
            )))
        }
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| errors::KrarupError::new_err(format!("cannot start {threads} threads: {e}")))
}

/// Every option as `krarup options` lists it: a list of (name, default, range, meaning), the
/// default as `--set` takes it.
#[pyfunction]
fn option_table() -> Vec<(&'static str, String, &'static str, &'static str)> {
    Options::table()
}

/// The compiled core of krarup.
/// For the tests of the boundary only: panic inside core work, as a broken invariant would,
/// with the interpreter released (`detached`) or kept (`guarded`), so that the conversion to
/// `InternalError` can be checked from Python.
#[pyfunction]
#[pyo3(signature = (message, release=true))]
fn _panic_in_core(py: Python<'_>, message: String, release: bool) -> PyResult<()> {
    let work = || -> () { panic!("{message}") };
    if release {
        errors::detached(py, work)
    } else {
        errors::guarded(work)
    }
}

#[pymodule]
fn _krarup(m: &Bound<'_, PyModule>) -> PyResult<()> {
    errors::register(m)?;
    m.add_class::<PyProject>()?;
    m.add_class::<PyResult_>()?;
    m.add_function(wrap_pyfunction!(read_project, m)?)?;
    m.add_function(wrap_pyfunction!(read_bal, m)?)?;
    m.add_function(wrap_pyfunction!(read_colmap, m)?)?;
    m.add_function(wrap_pyfunction!(adjust, m)?)?;
    m.add_function(wrap_pyfunction!(default_options, m)?)?;
    m.add_function(wrap_pyfunction!(option_table, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_in_core, m)?)?;
    m.add_function(wrap_pyfunction!(_check_results_folder, m)?)?;
    m.add_function(wrap_pyfunction!(_check_export, m)?)?;
    m.add_class::<network::PyNetworkResult>()?;
    m.add_function(wrap_pyfunction!(network::adjust_linear, m)?)?;
    m.add_function(wrap_pyfunction!(network::adjust_nonlinear, m)?)?;
    m.add_function(wrap_pyfunction!(orient::orient_absolute, m)?)?;
    m.add_function(wrap_pyfunction!(orient::orient_relative, m)?)?;
    m.add_function(wrap_pyfunction!(orient::orient_resection, m)?)?;
    m.add("OPTION_NAMES", Options::NAMES.to_vec())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

/// The local approximation's sample and stated error, for `Result.precision`.
fn approximation_dict<'py>(
    py: Python<'py>,
    a: &krarup_core::solve::Approximation,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let summary = |e: &krarup_core::robust::ErrorSummary| -> PyResult<Option<Bound<'py, PyDict>>> {
        if e.count == 0 {
            return Ok(None);
        }
        let s = PyDict::new(py);
        s.set_item("count", e.count)?;
        s.set_item("mean", e.mean)?;
        s.set_item("p95", e.p95)?;
        s.set_item("max", e.max)?;
        Ok(Some(s))
    };
    d.set_item("sample", a.groups.len())?;
    d.set_item("sample_seed", krarup_core::solve::SAMPLE_SEED)?;
    d.set_item(
        "sample_groups",
        PyArray1::from_vec(py, a.groups.iter().map(|&g| g as i64).collect()),
    )?;
    d.set_item(
        "sample_exact_redundancy",
        PyArray1::from_slice(py, &a.exact_redundancy),
    )?;
    d.set_item("redundancy_error", summary(&a.redundancy_error)?)?;
    d.set_item(
        "control_groups",
        PyArray1::from_vec(py, a.control_groups.iter().map(|&g| g as i64).collect()),
    )?;
    d.set_item(
        "control_redundancy_error",
        summary(&a.control_redundancy_error)?,
    )?;
    d.set_item("point_sd_error", summary(&a.point_sd_error)?)?;
    d.set_item("image_sd_error", summary(&a.image_sd_error)?)?;
    d.set_item("redundancy_exact_sum", a.redundancy_exact_sum)?;
    d.set_item(
        "redundancy_overstatement_total",
        a.redundancy_overstatement_total,
    )?;
    Ok(d)
}

/// A BAL or COLMAP block that cannot be set up (a point seen once) as
/// the geometry error of its input, which then names the file or folder; options stay
/// options errors.
fn located(input: &std::path::Path, e: Error) -> Error {
    match e {
        Error::Block(error) if !matches!(error, krarup_core::BlockError::Options(_)) => {
            Error::Geometry {
                file: input.to_path_buf(),
                error,
            }
        }
        other => other,
    }
}
