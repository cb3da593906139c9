//! `roadpred._core`: the PyO3 binding of `roadpred-core`.
//!
//! This crate only converts types and errors (one `From<CoreError> for PyErr`). Two opaque
//! handles cross the boundary, `Network` (graph + R-tree) and `Ubodt`; bulk data crosses as
//! numpy arrays, one `match_batch` call serves a whole batch of trajectories, and the GIL is
//! released while Rust works. Options are required keyword arguments: their defaults live
//! once, in `roadpred.matching.MatchConfig`, and the checks in the core. The matcher's options
//! cross as one dict, `options=` (`options::MatchOptions`, keys `_core.MATCH_OPTIONS`), built
//! by `roadpred.matching.core_match_options` and read by `match_batch` and `OnlineMatcher`.
//!
//! ```python
//! from roadpred import _core
//! from roadpred.matching import MatchConfig, core_match_options
//! ub = _core.Ubodt.build(net.core, delta_m=3000.0, fingerprint=net.fingerprint, threads=0)
//! opts = core_match_options(MatchConfig(), net)
//! raw = _core.match_batch(net.core, ub, x, y, offsets, options=opts, route_cache_bytes=0,
//!                         threads=0, chunk=4096)
//! ```

use std::sync::Arc;

use numpy::ndarray::ArrayView1;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;

use roadpred_core::graph::{Graph, GraphInput};
use roadpred_core::spatial::SegmentIndex;
use roadpred_core::turn_route;
use roadpred_core::{Error, ErrorKind};

mod matching;
mod online;
mod options;

/// The one conversion of core errors into Python exceptions.
struct CoreError(Error);

impl From<Error> for CoreError {
    fn from(e: Error) -> Self {
        CoreError(e)
    }
}

impl From<CoreError> for PyErr {
    fn from(e: CoreError) -> Self {
        match e.0.kind {
            ErrorKind::Io => PyOSError::new_err(e.0.message),
            _ => PyValueError::new_err(e.0.message),
        }
    }
}

/// A road-segment graph with its spatial index (metric coordinates).
#[pyclass(frozen, module = "roadpred._core")]
pub struct Network {
    graph: Arc<Graph>,
    index: Arc<SegmentIndex>,
}

impl Network {
    pub fn graph(&self) -> &Arc<Graph> {
        &self.graph
    }
    pub fn index(&self) -> &Arc<SegmentIndex> {
        &self.index
    }
}

/// A numpy view of a slice owned by `owner` (no copy). Safe because the graph behind `owner`
/// is immutable and lives at least as long as the returned array holds a reference to `owner`.
fn view<'py>(owner: &Bound<'py, Network>, data: &[u32]) -> Bound<'py, PyArray1<u32>> {
    let a = ArrayView1::from(data);
    unsafe { PyArray1::borrow_from_array(&a, owner.clone().into_any()) }
}

#[pymethods]
impl Network {
    #[new]
    #[pyo3(signature = (n_nodes, u, v, length_m, geom_offsets, xy, *, drop_uturns = false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        n_nodes: u32,
        u: PyReadonlyArray1<'_, u32>,
        v: PyReadonlyArray1<'_, u32>,
        length_m: PyReadonlyArray1<'_, f64>,
        geom_offsets: PyReadonlyArray1<'_, u32>,
        xy: PyReadonlyArray2<'_, f64>,
        drop_uturns: bool,
    ) -> PyResult<Self> {
        let xy = xy.as_array();
        if xy.ncols() != 2 {
            return Err(PyValueError::new_err(format!(
                "xy must have shape (n_vertices, 2), got {:?}",
                xy.shape()
            )));
        }
        let input = GraphInput {
            n_nodes,
            u: u.as_array().to_vec(),
            v: v.as_array().to_vec(),
            length_m: length_m.as_array().to_vec(),
            geom_offsets: geom_offsets.as_array().to_vec(),
            xy: xy.rows().into_iter().map(|r| [r[0], r[1]]).collect(),
            drop_uturns,
        };
        let (graph, index) = py
            .allow_threads(|| -> Result<_, Error> {
                let g = Graph::new(input)?;
                let idx = SegmentIndex::new(&g);
                Ok((g, idx))
            })
            .map_err(CoreError)?;
        Ok(Self {
            graph: Arc::new(graph),
            index: Arc::new(index),
        })
    }

    #[getter]
    fn n_segments(&self) -> usize {
        self.graph.n_segments()
    }

    #[getter]
    fn n_nodes(&self) -> usize {
        self.graph.n_nodes()
    }

    /// Successor CSR `(offsets, targets)` as read-only numpy views of Rust memory.
    fn successors_csr<'py>(
        slf: &Bound<'py, Self>,
    ) -> (Bound<'py, PyArray1<u32>>, Bound<'py, PyArray1<u32>>) {
        let (o, t) = slf.get().graph.succ_csr();
        (view(slf, o), view(slf, t))
    }

    /// Predecessor CSR `(offsets, targets)` as read-only numpy views of Rust memory.
    fn predecessors_csr<'py>(
        slf: &Bound<'py, Self>,
    ) -> (Bound<'py, PyArray1<u32>>, Bound<'py, PyArray1<u32>>) {
        let (o, t) = slf.get().graph.pred_csr();
        (view(slf, o), view(slf, t))
    }

    /// Batch k-nearest-segment query.
    ///
    /// Returns flat arrays `(point, edge, dist, offset, px, py)`: one row per candidate,
    /// grouped by query point in input order, nearest first within a point.
    #[pyo3(signature = (x, y, *, k, radius_m))]
    #[allow(clippy::type_complexity)]
    fn nearest<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        y: PyReadonlyArray1<'py, f64>,
        k: usize,
        radius_m: f64,
    ) -> PyResult<(
        Bound<'py, PyArray1<u32>>,
        Bound<'py, PyArray1<u32>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
    )> {
        let x = x.as_array().to_vec();
        let y = y.as_array().to_vec();
        if x.len() != y.len() {
            return Err(PyValueError::new_err(format!(
                "x and y must have the same length (got {} and {})",
                x.len(),
                y.len()
            )));
        }
        if radius_m.is_nan() || radius_m < 0.0 {
            return Err(PyValueError::new_err(format!(
                "radius_m must be a non-negative number, got {radius_m}"
            )));
        }
        let (g, idx) = (self.graph.clone(), self.index.clone());
        let cols = py.allow_threads(move || {
            let mut cols: (Vec<u32>, Vec<u32>, Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) =
                Default::default();
            for (i, (&px, &py_)) in x.iter().zip(&y).enumerate() {
                for c in idx.nearest(&g, [px, py_], k, radius_m) {
                    cols.0.push(i as u32);
                    cols.1.push(c.edge);
                    cols.2.push(c.dist);
                    cols.3.push(c.offset);
                    cols.4.push(c.point[0]);
                    cols.5.push(c.point[1]);
                }
            }
            cols
        });
        Ok((
            cols.0.into_pyarray(py),
            cols.1.into_pyarray(py),
            cols.2.into_pyarray(py),
            cols.3.into_pyarray(py),
            cols.4.into_pyarray(py),
            cols.5.into_pyarray(py),
        ))
    }

    /// Least turn-priced route costs (`roadpred_core::turn_route::route_costs`): from the end of
    /// `sources[q]` to the start of each of `targets[target_offsets[q]:target_offsets[q + 1]]`,
    /// bounded by `bounds[q]` (`inf` above it); `turn_cost_m` per radian of heading change.
    #[pyo3(signature = (sources, target_offsets, targets, bounds, *, turn_cost_m))]
    fn route_costs<'py>(
        &self,
        py: Python<'py>,
        sources: PyReadonlyArray1<'py, u32>,
        target_offsets: PyReadonlyArray1<'py, u64>,
        targets: PyReadonlyArray1<'py, u32>,
        bounds: PyReadonlyArray1<'py, f64>,
        turn_cost_m: f64,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (s, o, t, b) = (
            sources.as_slice()?,
            target_offsets.as_slice()?,
            targets.as_slice()?,
            bounds.as_slice()?,
        );
        let g = &self.graph;
        let out = py
            .allow_threads(|| turn_route::route_costs(g, turn_cost_m, s, o, t, b))
            .map_err(CoreError)?;
        Ok(out.into_pyarray(py))
    }

    /// Heading change (radians, 0 to pi) from the end of `a[i]` into the start of `b[i]`, as
    /// the turn-priced searches price it.
    fn turn_angles<'py>(
        &self,
        py: Python<'py>,
        a: PyReadonlyArray1<'py, u32>,
        b: PyReadonlyArray1<'py, u32>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (a, b) = (a.as_slice()?, b.as_slice()?);
        let n = self.graph.n_segments() as u32;
        if a.len() != b.len() {
            return Err(PyValueError::new_err(format!(
                "a and b must have the same length (got {} and {})",
                a.len(),
                b.len()
            )));
        }
        if let Some(e) = a.iter().chain(b).find(|&&e| e >= n) {
            return Err(PyValueError::new_err(format!(
                "segment {e} out of range 0..{n}"
            )));
        }
        let g = &self.graph;
        let out: Vec<f64> = a
            .iter()
            .zip(b)
            .map(|(&e, &f)| turn_route::turn_angle(g, e, f))
            .collect();
        Ok(out.into_pyarray(py))
    }

    fn __repr__(&self) -> String {
        format!(
            "Network(n_segments={}, n_nodes={})",
            self.graph.n_segments(),
            self.graph.n_nodes()
        )
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Network>()?;
    matching::register(m)?;
    online::register(m)?;
    options::register(m)?;
    Ok(())
}
