//! Bindings of `bow`: `BowVocabulary` (tree, transform, training, `.bin` files),
//! `BowInvertedFile` (the inverted-file database) and `bow_score`. Validated numpy in
//! (through `validate`), numpy out, the GIL released around the work.

use super::validate::{to_py_err, u8_rows, vector_1d};
use crate::bow::{self, BowVector, Database, TrainOptions, Vocabulary, DESCRIPTOR_BYTES};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use std::path::PathBuf;
use std::sync::RwLock;

fn descriptor_arg(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<bow::Descriptor>> {
    let (bytes, _) = u8_rows(obj, name, DESCRIPTOR_BYTES)?;
    bow::descriptors(&bytes).map_err(to_py_err)
}

fn bow_arg(words: &Bound<'_, PyAny>, weights: &Bound<'_, PyAny>, name: &str, num_words: Option<usize>) -> PyResult<BowVector> {
    let w = vector_1d::<i32>(words, &format!("{name} words"))?;
    if let Some(i) = w.iter().position(|&v| v < 0) {
        return Err(PyValueError::new_err(format!("{name} words must be >= 0; entry {i} is {}", w[i])));
    }
    let v = vector_1d::<f64>(weights, &format!("{name} weights"))?;
    BowVector::new(w.into_iter().map(|x| x as u32).collect(), v, num_words, name).map_err(to_py_err)
}

fn words_array<'py>(py: Python<'py>, words: &[u32]) -> Bound<'py, PyArray1<i32>> {
    words.iter().map(|&w| w as i32).collect::<Vec<i32>>().into_pyarray(py)
}

fn pool(threads: Option<usize>) -> PyResult<Option<rayon::ThreadPool>> {
    match threads {
        None => Ok(None),
        Some(0) => Err(PyValueError::new_err("threads must be >= 1 (or None for the default pool)")),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map(Some)
            .map_err(|e| PyValueError::new_err(format!("threads: cannot start {n} threads ({e})"))),
    }
}

/// BowVocabulary: the vocabulary tree (construct with `from_arrays`, `load` or `train`).
#[pyclass(frozen, name = "BowVocabulary", module = "mambavo._core")]
pub struct PyVocabulary {
    inner: Vocabulary,
}

#[pymethods]
impl PyVocabulary {
    /// from_arrays(k, levels, centroids (n,32) uint8, children (n*k,) int32 (the n × k
    /// table, row-major, −1 for none), node_word (n,) int32, idf (W,) float64, info: str)
    /// -> BowVocabulary. The table must be in the
    /// canonical layout that `train` writes (breadth-first, children consecutive).
    #[staticmethod]
    #[allow(clippy::too_many_arguments)]
    fn from_arrays(
        k: usize,
        levels: usize,
        centroids: &Bound<'_, PyAny>,
        children: &Bound<'_, PyAny>,
        node_word: &Bound<'_, PyAny>,
        idf: &Bound<'_, PyAny>,
        info: String,
    ) -> PyResult<Self> {
        let c = descriptor_arg(centroids, "centroids")?;
        let ch = vector_1d::<i32>(children, "children")?;
        let nw = vector_1d::<i32>(node_word, "node_word")?;
        let idf = vector_1d::<f64>(idf, "idf")?;
        Vocabulary::from_table(k, levels, c, &ch, &nw, idf, info)
            .map(|inner| PyVocabulary { inner })
            .map_err(to_py_err)
    }

    /// load(path) -> BowVocabulary: reads a `.bin` file (ValueError naming it when it is
    /// truncated, corrupt or not a vocabulary).
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        py.detach(|| Vocabulary::load(&path)).map(|inner| PyVocabulary { inner }).map_err(to_py_err)
    }

    /// save(path): writes the `.bin` file.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| self.inner.save(&path)).map_err(to_py_err)
    }

    /// to_bytes() -> bytes: the `.bin` encoding.
    fn to_bytes<'py>(&self, py: Python<'py>) -> Bound<'py, pyo3::types::PyBytes> {
        let b = py.detach(|| self.inner.to_bytes());
        pyo3::types::PyBytes::new(py, &b)
    }

    /// from_bytes(data, name="<bytes>") -> BowVocabulary.
    #[staticmethod]
    #[pyo3(signature = (data, name="<bytes>"))]
    fn from_bytes(py: Python<'_>, data: &[u8], name: &str) -> PyResult<Self> {
        py.detach(|| Vocabulary::from_bytes(data, name)).map(|inner| PyVocabulary { inner }).map_err(to_py_err)
    }

    /// train(descriptors (N,32) uint8, offsets (I+1,) int64, k, levels, seed=0,
    /// iterations=10, info="", threads=None) -> BowVocabulary. Image i has descriptors
    /// offsets[i]..offsets[i+1]; `threads` runs on a private pool of that many threads
    /// (the result does not depend on it).
    #[staticmethod]
    #[pyo3(signature = (descriptors, offsets, k, levels, seed=0, iterations=10, info=String::new(), threads=None))]
    #[allow(clippy::too_many_arguments)]
    fn train(
        py: Python<'_>,
        descriptors: &Bound<'_, PyAny>,
        offsets: &Bound<'_, PyAny>,
        k: usize,
        levels: usize,
        seed: u64,
        iterations: usize,
        info: String,
        threads: Option<usize>,
    ) -> PyResult<Self> {
        let d = descriptor_arg(descriptors, "descriptors")?;
        let off = vector_1d::<i64>(offsets, "offsets")?;
        if off.first() != Some(&0) || off.last() != Some(&(d.len() as i64)) || off.windows(2).any(|w| w[0] > w[1]) {
            return Err(PyValueError::new_err(format!(
                "offsets must rise from 0 to the number of descriptors ({})",
                d.len()
            )));
        }
        let images: Vec<_> = off.windows(2).map(|w| w[0] as usize..w[1] as usize).collect();
        let opts = TrainOptions { k, levels, seed, iterations };
        let pool = pool(threads)?;
        py.detach(|| match &pool {
            Some(p) => p.install(|| bow::train(&d, &images, &opts, info)),
            None => bow::train(&d, &images, &opts, info),
        })
        .map(|inner| PyVocabulary { inner })
        .map_err(to_py_err)
    }

    /// words_of(descriptors (N,32) uint8) -> (N,) int32 word ids.
    fn words_of<'py>(&self, py: Python<'py>, descriptors: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<i32>>> {
        let d = descriptor_arg(descriptors, "descriptors")?;
        let w = py.detach(|| self.inner.words(&d));
        Ok(words_array(py, &w))
    }

    /// transform(descriptors (N,32) uint8) -> (words int32, weights float64): the
    /// L1-normalised TF-IDF vector.
    #[allow(clippy::type_complexity)]
    fn transform<'py>(
        &self,
        py: Python<'py>,
        descriptors: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray1<i32>>, Bound<'py, PyArray1<f64>>)> {
        let d = descriptor_arg(descriptors, "descriptors")?;
        let v = py.detach(|| self.inner.transform(&d));
        Ok((words_array(py, &v.words), v.weights.into_pyarray(py)))
    }

    #[getter]
    fn k(&self) -> usize {
        self.inner.k()
    }
    #[getter]
    fn levels(&self) -> usize {
        self.inner.levels()
    }
    #[getter]
    fn num_nodes(&self) -> usize {
        self.inner.num_nodes()
    }
    #[getter]
    fn num_words(&self) -> usize {
        self.inner.num_words()
    }
    #[getter]
    fn info(&self) -> &str {
        self.inner.info()
    }

    /// centroids() -> (n, 32) uint8.
    fn centroids<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<u8>>> {
        let data: Vec<u8> = self.inner.centroids().iter().flat_map(bow::descriptor_bytes).collect();
        let a = Array2::from_shape_vec((self.inner.num_nodes(), DESCRIPTOR_BYTES), data)
            .map_err(|e| PyValueError::new_err(format!("internal shape error: {e}")))?;
        Ok(a.into_pyarray(py))
    }

    /// children() -> (n, k) int32, −1 for none.
    fn children<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i32>>> {
        let a = Array2::from_shape_vec((self.inner.num_nodes(), self.inner.k()), self.inner.children_table())
            .map_err(|e| PyValueError::new_err(format!("internal shape error: {e}")))?;
        Ok(a.into_pyarray(py))
    }

    /// node_word() -> (n,) int32, −1 on inner nodes.
    fn node_word<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i32>> {
        self.inner.node_word().to_vec().into_pyarray(py)
    }

    /// idf() -> (W,) float64.
    fn idf<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.inner.idf().to_vec().into_pyarray(py)
    }
}

/// bow_score(words_a, weights_a, words_b, weights_b) -> float: DBoW2's L1 score
/// Σ min(a_i, b_i) of two sparse vectors (words strictly increasing).
#[pyfunction]
fn bow_score(
    words_a: &Bound<'_, PyAny>,
    weights_a: &Bound<'_, PyAny>,
    words_b: &Bound<'_, PyAny>,
    weights_b: &Bound<'_, PyAny>,
) -> PyResult<f64> {
    let a = bow_arg(words_a, weights_a, "a", None)?;
    let b = bow_arg(words_b, weights_b, "b", None)?;
    Ok(bow::score(&a, &b))
}

/// BowInvertedFile(num_words): the inverted file of a BoW database. Thread-safe: queries
/// share a read lock, `add` takes the write lock.
#[pyclass(frozen, name = "BowInvertedFile", module = "mambavo._core")]
struct PyDatabase {
    inner: RwLock<Database>,
    num_words: usize,
}

impl PyDatabase {
    fn read(&self) -> std::sync::RwLockReadGuard<'_, Database> {
        self.inner.read().unwrap_or_else(|e| e.into_inner())
    }
}

#[pymethods]
impl PyDatabase {
    #[new]
    fn new(num_words: usize) -> PyResult<Self> {
        if num_words == 0 {
            return Err(PyValueError::new_err("num_words must be >= 1"));
        }
        Ok(PyDatabase { inner: RwLock::new(Database::new(num_words)), num_words })
    }

    /// add(key, timestamp, words, weights) -> slot.
    fn add(&self, py: Python<'_>, key: i64, timestamp: f64, words: &Bound<'_, PyAny>, weights: &Bound<'_, PyAny>) -> PyResult<usize> {
        let v = bow_arg(words, weights, "bow", Some(self.num_words))?;
        py.detach(|| self.inner.write().unwrap_or_else(|e| e.into_inner()).add(key, timestamp, v)).map_err(to_py_err)
    }

    /// scores(words, weights) -> (len,) float64: the L1 score against every entry.
    fn scores<'py>(&self, py: Python<'py>, words: &Bound<'py, PyAny>, weights: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let v = bow_arg(words, weights, "bow", Some(self.num_words))?;
        Ok(py.detach(|| self.read().scores(&v)).into_pyarray(py))
    }

    /// query(words, weights, max_results=None, min_score=0.0, max_key=None,
    /// max_timestamp=None) -> (keys int64, timestamps float64, scores float64), best first
    /// (ties: smaller key first), keeping entries with key <= max_key and timestamp <=
    /// max_timestamp when given, and score >= min_score (> 0 when min_score <= 0).
    #[pyo3(signature = (words, weights, max_results=None, min_score=0.0, max_key=None, max_timestamp=None))]
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    fn query<'py>(
        &self,
        py: Python<'py>,
        words: &Bound<'py, PyAny>,
        weights: &Bound<'py, PyAny>,
        max_results: Option<usize>,
        min_score: f64,
        max_key: Option<i64>,
        max_timestamp: Option<f64>,
    ) -> PyResult<(Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
        let v = bow_arg(words, weights, "bow", Some(self.num_words))?;
        if max_results == Some(0) {
            return Err(PyValueError::new_err("max_results must be >= 1"));
        }
        if min_score.is_nan() || max_timestamp.is_some_and(f64::is_nan) {
            return Err(PyValueError::new_err("min_score and max_timestamp must not be NaN"));
        }
        let hits = py.detach(|| {
            self.read().query(&v, max_results, min_score, |key, ts| {
                max_key.is_none_or(|m| key <= m) && max_timestamp.is_none_or(|m| ts <= m)
            })
        });
        let keys: Vec<i64> = hits.iter().map(|h| h.key).collect();
        let ts: Vec<f64> = hits.iter().map(|h| h.timestamp).collect();
        let sc: Vec<f64> = hits.iter().map(|h| h.score).collect();
        Ok((keys.into_pyarray(py), ts.into_pyarray(py), sc.into_pyarray(py)))
    }

    fn __len__(&self) -> usize {
        self.read().len()
    }

    #[getter]
    fn num_words(&self) -> usize {
        self.num_words
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyVocabulary>()?;
    m.add_class::<PyDatabase>()?;
    m.add_function(wrap_pyfunction!(bow_score, m)?)
}
