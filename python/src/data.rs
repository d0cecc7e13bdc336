//! Expert datasets from Python: the multi-core generator `coin data gen` runs, and dataset
//! folders read back as episodes.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use coin_env::dataset::{self, DatasetSpec};
use coin_env::export::StateJson;
use coin_env::spaces::parse_spec;
use coin_env::{Combination, Split};
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::value_error;

/// Generates `episodes` expert episodes of every combination `combinations` names (a spec, as
/// `--combos`: `all`, or `obs:action:instruction` items with `*`) into the dataset folder
/// `out`, on `threads` threads (0: every core), outside the GIL. A folder that holds part of
/// it is completed; Ctrl-C stops cleanly, keeping every finished file. `progress(done, total)`
/// is called about ten times a second. Returns what was written.
#[pyfunction]
#[pyo3(signature = (out, combinations, episodes, split = "train", threads = 0, progress = None))]
pub fn generate<'py>(
    py: Python<'py>,
    out: PathBuf,
    combinations: &str,
    episodes: u64,
    split: &str,
    threads: usize,
    progress: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let combos = parse_spec(combinations).map_err(value_error)?;
    let split: Split = split.parse().map_err(value_error)?;
    if episodes == 0 {
        return Err(value_error("episodes 0 asks for nothing; give at least 1"));
    }
    let spec = DatasetSpec { combos, episodes, split };
    let total = spec.combos.len() as u64 * episodes;
    let (done, stop) = (AtomicU64::new(0), AtomicBool::new(false));
    let report = std::thread::scope(|scope| -> PyResult<_> {
        let worker = scope.spawn(|| dataset::generate(&out, &spec, threads, &|n| _ = done.fetch_add(n, Ordering::Relaxed), &stop));
        // The caller's thread waits outside the GIL and looks for Ctrl-C between waits.
        while !worker.is_finished() {
            py.detach(|| std::thread::sleep(Duration::from_millis(100)));
            if let Err(interrupt) = py.check_signals() {
                stop.store(true, Ordering::Relaxed);
                let _ = worker.join();
                return Err(interrupt);
            }
            if let Some(p) = &progress {
                p.call1((done.load(Ordering::Relaxed), total))?;
            }
        }
        Ok(worker.join().expect("the generator does not panic"))
    })?;
    let report = report.map_err(value_error)?;
    let d = PyDict::new(py);
    d.set_item("written", report.written)?;
    d.set_item("kept", report.kept)?;
    d.set_item("episodes", report.episodes)?;
    Ok(d)
}

/// A dataset folder of `coin data gen` (or [`generate`]), each file checked when read.
#[pyclass(module = "coin_gym._core")]
pub struct Dataset {
    inner: dataset::Dataset,
}

#[pymethods]
impl Dataset {
    #[new]
    fn open(dir: PathBuf) -> PyResult<Dataset> {
        Ok(Dataset { inner: dataset::Dataset::open(&dir).map_err(value_error)? })
    }

    #[getter]
    fn combinations(&self) -> Vec<String> {
        self.inner.combos().iter().map(|c| c.to_string()).collect()
    }

    #[getter]
    fn split(&self) -> &'static str {
        self.inner.manifest.split.name()
    }

    #[getter]
    fn episodes_per_combination(&self) -> u64 {
        self.inner.manifest.episodes_per_combination
    }

    /// Every episode of `combination`: its index in the split (what `CoinEnv.reset(seed=...)`
    /// takes to play it again), world seed, instruction, initial state (as `coin data export`
    /// writes it) and the expert's actions.
    fn episodes<'py>(&self, py: Python<'py>, combination: &str) -> PyResult<Vec<Bound<'py, PyDict>>> {
        let combo: Combination = combination.parse().map_err(value_error)?;
        let records = py.detach(|| self.inner.episodes(combo)).map_err(value_error)?;
        let base = self.inner.manifest.split.seed(0);
        records
            .into_iter()
            .map(|r| {
                let d = PyDict::new(py);
                d.set_item("combination", combo.to_string())?;
                d.set_item("episode", r.episode.seed - base)?;
                d.set_item("seed", r.episode.seed)?;
                d.set_item("instruction", r.episode.instruction.text())?;
                d.set_item("initial_state", state_json(py, &StateJson::of(&r.episode.initial))?)?;
                d.set_item("actions", r.actions.into_pyarray(py))?;
                Ok(d)
            })
            .collect()
    }
}

/// A state as the Python objects `json.loads` makes of `coin data export`'s `initial_state`.
pub fn state_json<'py>(py: Python<'py>, s: &StateJson) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(s).expect("a state serializes");
    py.import("json")?.call_method1("loads", (text,))
}
