//! `Agent`: a trained run's modules acting on observations from Python, through the model
//! and batch code `coin eval` uses.

use std::collections::{BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::Mutex;

use candle_core::Device;
use coin_env::observation::{INVENTORY_LEN, INVENTORY_ROWS, LIST_LEN, LIST_ROWS};
use coin_env::{Combination, ObservationSpace};
use coin_modules::CoinTokenizer;
use coin_modules::batch::BatchEncoder;
use coin_modules::checkpoint::RunDir;
use coin_modules::model::{CoinModel, Learning, Source};
use coin_modules::perception::{InventoryInput, ObsInput};
use coin_modules::train::RunManifest;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyKeyError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use crate::value_error;

/// A trained agent (`coin train`'s run folder), on the CPU.
#[pyclass(module = "coin_gym._core")]
pub struct Agent {
    model: CoinModel,
    encoder: BatchEncoder,
    image_size: usize,
    observation_spaces: Vec<ObservationSpace>,
    seen: BTreeSet<Combination>,
    /// Instructions seen so far and their tokens: an episode's instruction comes with every
    /// step, and the world has a few thousand (`coin eval` tokenizes one per episode).
    instructions: Mutex<HashMap<String, Vec<u32>>>,
}

/// More distinct instructions than the world has: past it the cache starts over.
const INSTRUCTION_CACHE: usize = 1 << 16;

#[pymethods]
impl Agent {
    #[new]
    fn new(run_dir: PathBuf) -> PyResult<Agent> {
        let load = || -> Result<Agent, String> {
            let run = RunDir(run_dir.clone());
            let manifest = RunManifest::read(&run).map_err(|e| e.to_string())?;
            let modules = manifest.modules(&run).map_err(|e| e.to_string())?;
            let tokenizer = CoinTokenizer::from_file(&run.tokenizer()).map_err(|e| e.to_string())?;
            let config = &manifest.config;
            let model = CoinModel::build(
                config,
                &manifest.observation_spaces.iter().copied().collect(),
                &manifest.action_spaces.iter().copied().collect(),
                Source::Run { dir: &modules, fill: false },
                &Learning::none(),
                &Device::Cpu,
            )
            .map_err(|e| e.to_string())?;
            let encoder = BatchEncoder::new(tokenizer, config.model.image_size).map_err(|e| e.to_string())?;
            Ok(Agent {
                model,
                encoder,
                image_size: config.model.image_size,
                observation_spaces: manifest.observation_spaces.clone(),
                seen: manifest.seen(),
                instructions: Mutex::default(),
            })
        };
        load().map_err(|e| PyValueError::new_err(format!("cannot load the agent in {}: {e}", run_dir.display())))
    }

    /// The image side the agent's TopView and SideView modules read.
    #[getter]
    fn image_size(&self) -> usize {
        self.image_size
    }

    /// The combinations it was trained on.
    #[getter]
    fn trained_on(&self) -> Vec<String> {
        self.seen.iter().map(|c| c.to_string()).collect()
    }

    /// Greedy actions for a batch of observations of `combination` (the vector env's
    /// observation `Dict`: arrays with a leading batch axis, strings as a tuple or as byte
    /// arrays), one per row.
    fn act<'py>(&self, py: Python<'py>, observations: &Bound<'py, PyDict>, combination: &str) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let combo: Combination = combination.parse().map_err(value_error)?;
        if !self.observation_spaces.contains(&combo.obs) {
            return Err(PyValueError::new_err(format!(
                "the agent has no perception module for {}; it has {:?}",
                combo.obs,
                self.observation_spaces.iter().map(|o| o.name()).collect::<Vec<_>>()
            )));
        }
        let instructions = strings(observations, "instruction")?;
        let n = instructions.len();
        let tokens = |texts: &[String]| -> PyResult<Vec<Vec<u32>>> { texts.iter().map(|t| self.encoder.tokenizer.encode(t).map_err(value_error)).collect() };
        let instruction_tokens = self.instruction_tokens(&instructions)?;
        let input = match combo.obs {
            ObservationSpace::Text | ObservationSpace::Symbol => {
                let texts = strings(observations, "observation")?;
                rows_match("observation", texts.len(), n)?;
                self.encoder.tokens_input(&tokens(&texts)?)
            }
            ObservationSpace::List => ObsInput::List {
                rows: floats(observations, "rows", &[n, LIST_ROWS, LIST_LEN / LIST_ROWS])?,
                mask: floats(observations, "mask", &[n, LIST_ROWS])?,
                inventory: inventory(observations, n)?,
            },
            ObservationSpace::Grid => ObsInput::Grid { cells: floats(observations, "cells", &[n, 13, 7, 7])?, inventory: inventory(observations, n)? },
            ObservationSpace::TopView | ObservationSpace::SideView => {
                let s = self.image_size;
                let hwc = bytes(observations, "image", &[n, s, s, 3])?;
                // Channels last (Gymnasium's images) to the model's channels first.
                let plane = s * s;
                let mut pixels = vec![0u8; n * 3 * plane];
                for (k, frame) in hwc.chunks_exact(3 * plane).enumerate() {
                    let out = &mut pixels[k * 3 * plane..(k + 1) * 3 * plane];
                    for (p, px) in frame.chunks_exact(3).enumerate() {
                        (out[p], out[plane + p], out[2 * plane + p]) = (px[0], px[1], px[2]);
                    }
                }
                ObsInput::Image { pixels, size: s, inventory: inventory(observations, n)? }
            }
        };
        let batch = self.encoder.encode_observed(combo.obs, combo.action, input, &instruction_tokens);
        let actions = py.detach(|| self.model.act(&batch)).map_err(value_error)?;
        Ok(actions.into_iter().map(i64::from).collect::<Vec<_>>().into_pyarray(py))
    }
}

impl Agent {
    fn instruction_tokens(&self, instructions: &[String]) -> PyResult<Vec<Vec<u32>>> {
        let mut cache = self.instructions.lock().expect("the instruction cache");
        if cache.len() > INSTRUCTION_CACHE {
            cache.clear();
        }
        instructions
            .iter()
            .map(|t| match cache.get(t) {
                Some(tokens) => Ok(tokens.clone()),
                None => {
                    let tokens = self.encoder.tokenizer.encode(t).map_err(value_error)?;
                    cache.insert(t.clone(), tokens.clone());
                    Ok(tokens)
                }
            })
            .collect()
    }
}

fn item<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key)?.ok_or_else(|| PyKeyError::new_err(format!("the observations have no '{key}'")))
}

fn rows_match(key: &str, got: usize, n: usize) -> PyResult<()> {
    if got != n {
        return Err(PyValueError::new_err(format!("'{key}' has {got} rows where the instructions have {n}")));
    }
    Ok(())
}

/// A tuple or list of str, or a `[n, width]` uint8 array of zero-padded bytes.
fn strings(d: &Bound<'_, PyDict>, key: &str) -> PyResult<Vec<String>> {
    let v = item(d, key)?;
    if v.is_instance_of::<PyString>() {
        return Err(PyValueError::new_err(format!("'{key}' is one string; act takes a batch (a tuple of strings, as the vector env gives)")));
    }
    if let Ok(a) = v.extract::<PyReadonlyArrayDyn<'_, u8>>() {
        let shape = a.shape().to_vec();
        let [_, width] = shape[..] else {
            return Err(PyValueError::new_err(format!("'{key}' has shape {shape:?}; byte strings are [n, width]")));
        };
        let data = a.as_slice()?.to_vec();
        return data
            .chunks(width.max(1))
            .map(|row| {
                let end = row.iter().position(|&b| b == 0).unwrap_or(row.len());
                String::from_utf8(row[..end].to_vec()).map_err(|_| PyValueError::new_err(format!("'{key}' holds bytes that are not UTF-8")))
            })
            .collect();
    }
    v.extract::<Vec<String>>().map_err(|_| PyValueError::new_err(format!("'{key}' must be a tuple of str or a uint8 array, not {}", v.get_type())))
}

fn checked_shape(key: &str, got: &[usize], want: &[usize]) -> PyResult<()> {
    if got != want {
        return Err(PyValueError::new_err(format!("'{key}' has shape {got:?}; the agent reads {want:?}")));
    }
    Ok(())
}

fn floats(d: &Bound<'_, PyDict>, key: &str, shape: &[usize]) -> PyResult<Vec<f32>> {
    let v = item(d, key)?;
    let a = v.extract::<PyReadonlyArrayDyn<'_, f32>>().map_err(|_| PyValueError::new_err(format!("'{key}' must be a float32 array")))?;
    checked_shape(key, a.shape(), shape)?;
    Ok(a.as_slice().map_or_else(|_| a.as_array().iter().copied().collect(), <[_]>::to_vec))
}

fn bytes(d: &Bound<'_, PyDict>, key: &str, shape: &[usize]) -> PyResult<Vec<u8>> {
    let v = item(d, key)?;
    let a = v.extract::<PyReadonlyArrayDyn<'_, u8>>().map_err(|_| PyValueError::new_err(format!("'{key}' must be a uint8 array")))?;
    checked_shape(key, a.shape(), shape)?;
    Ok(a.as_slice().map_or_else(|_| a.as_array().iter().copied().collect(), <[_]>::to_vec))
}

fn inventory(d: &Bound<'_, PyDict>, n: usize) -> PyResult<InventoryInput> {
    Ok(InventoryInput {
        rows: floats(d, "inventory", &[n, INVENTORY_ROWS, INVENTORY_LEN / INVENTORY_ROWS])?,
        mask: floats(d, "inventory_mask", &[n, INVENTORY_ROWS])?,
    })
}
