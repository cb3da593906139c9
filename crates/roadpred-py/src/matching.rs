//! Binding of the UBODT and the FMM matcher: an opaque `Ubodt` handle and one batch call that
//! takes flat numpy columns and returns flat numpy columns (CSR offsets for ragged data).

use std::path::PathBuf;
use std::sync::Arc;

use numpy::{IntoPyArray, PyReadonlyArray1};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use roadpred_core::fmm::{check_batch, MatchResult, Matcher};
use roadpred_core::graph::Graph;
use roadpred_core::route_cost::Stop;
use roadpred_core::ubodt::{OnDemand, Routes, Ubodt as CoreUbodt};
use roadpred_core::{Error, ErrorKind};

use crate::options::MatchOptions;
use crate::{CoreError, Network};

fn pool(threads: usize) -> PyResult<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| PyValueError::new_err(format!("cannot start {threads} threads: {e}")))
}

/// What a `Ubodt` handle holds: a table (heap or memory-mapped file) or on-demand rows.
/// Cloning shares the rows (an online matcher keeps one for its sessions).
#[derive(Clone)]
pub(crate) enum Inner {
    Table(Arc<CoreUbodt>),
    OnDemand(Arc<OnDemand>),
}

/// An upper-bounded origin-destination table of shortest paths between intersections, or its
/// on-demand stand-in (rows computed per source on first use, kept for the handle's life).
#[pyclass(frozen, module = "roadpred._core")]
pub struct Ubodt {
    inner: Inner,
    graph: Arc<Graph>,
    fingerprint: String,
}

impl Ubodt {
    fn table(ub: CoreUbodt, graph: Arc<Graph>) -> Self {
        let fingerprint = ub.fingerprint().to_owned();
        Self {
            inner: Inner::Table(Arc::new(ub)),
            graph,
            fingerprint,
        }
    }
}

impl Ubodt {
    pub(crate) fn inner(&self) -> &Inner {
        &self.inner
    }
}

impl Inner {
    pub(crate) fn routes(&self) -> Routes<'_> {
        match self {
            Inner::Table(u) => Routes::Table(u),
            Inner::OnDemand(o) => Routes::OnDemand(o),
        }
    }
}

#[pymethods]
impl Ubodt {
    /// Build the table for `network` in memory with a bounded Dijkstra from every node.
    #[staticmethod]
    #[pyo3(signature = (network, *, delta_m, fingerprint, threads))]
    fn build(
        py: Python<'_>,
        network: &Network,
        delta_m: f64,
        fingerprint: &str,
        threads: usize,
    ) -> PyResult<Self> {
        let g = network.graph().clone();
        let fp = fingerprint.to_owned();
        let pool = pool(threads)?;
        let g2 = g.clone();
        let ub = py
            .allow_threads(move || pool.install(|| CoreUbodt::build(&g2, delta_m, &fp)))
            .map_err(CoreError)?;
        Ok(Self::table(ub, g))
    }

    /// Build the table straight into the file `path` and map it (not atomic by itself: write
    /// to a temporary path and rename).
    #[staticmethod]
    #[pyo3(signature = (network, path, *, delta_m, fingerprint, threads))]
    fn build_file(
        py: Python<'_>,
        network: &Network,
        path: PathBuf,
        delta_m: f64,
        fingerprint: &str,
        threads: usize,
    ) -> PyResult<Self> {
        let g = network.graph().clone();
        let fp = fingerprint.to_owned();
        let pool = pool(threads)?;
        let g2 = g.clone();
        let ub = py
            .allow_threads(move || pool.install(|| CoreUbodt::build_file(&g2, delta_m, &fp, &path)))
            .map_err(CoreError)?;
        Ok(Self::table(ub, g))
    }

    /// Rows computed on first use by a bounded Dijkstra from each source the matcher asks for.
    #[staticmethod]
    #[pyo3(signature = (network, *, delta_m, fingerprint))]
    fn on_demand(network: &Network, delta_m: f64, fingerprint: &str) -> PyResult<Self> {
        let g = network.graph().clone();
        let od = OnDemand::new(&g, delta_m).map_err(CoreError)?;
        Ok(Self {
            inner: Inner::OnDemand(Arc::new(od)),
            graph: g,
            fingerprint: fingerprint.to_owned(),
        })
    }

    /// `(rows, bytes, rows_per_source)` the table for `delta_m` would have, from a bounded
    /// Dijkstra over `samples` sources spread over the network.
    #[staticmethod]
    #[pyo3(signature = (network, *, delta_m, samples, threads))]
    fn estimate(
        py: Python<'_>,
        network: &Network,
        delta_m: f64,
        samples: usize,
        threads: usize,
    ) -> PyResult<(f64, f64, f64)> {
        let g = network.graph().clone();
        let pool = pool(threads)?;
        let e = py
            .allow_threads(move || pool.install(|| CoreUbodt::estimate(&g, delta_m, samples)))
            .map_err(CoreError)?;
        Ok((e.rows, e.bytes, e.rows_per_source))
    }

    /// Map a table saved by `save` or `build_file`, checked against `network` (and the
    /// fingerprint and delta_m when given).
    #[staticmethod]
    #[pyo3(signature = (network, path, *, fingerprint = None, delta_m = None))]
    fn load(
        py: Python<'_>,
        network: &Network,
        path: PathBuf,
        fingerprint: Option<String>,
        delta_m: Option<f64>,
    ) -> PyResult<Self> {
        let g = network.graph().clone();
        let g2 = g.clone();
        let ub = py
            .allow_threads(move || CoreUbodt::load(&path, &g2, fingerprint.as_deref(), delta_m))
            .map_err(CoreError)?;
        Ok(Self::table(ub, g))
    }

    /// Write the table to `path` (not atomic by itself: write to a temporary path and rename).
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        let Inner::Table(ub) = &self.inner else {
            return Err(PyValueError::new_err(
                "an on-demand UBODT has no table to save",
            ));
        };
        let ub = ub.clone();
        py.allow_threads(move || ub.save(&path))
            .map_err(CoreError)?;
        Ok(())
    }

    /// Check every row chunk of the table against its checksum (reads the whole table).
    fn verify(&self, py: Python<'_>) -> PyResult<()> {
        if let Inner::Table(ub) = &self.inner {
            let ub = ub.clone();
            py.allow_threads(move || ub.verify()).map_err(CoreError)?;
        }
        Ok(())
    }

    /// `"table"` or `"on_demand"`.
    #[getter]
    fn mode(&self) -> &'static str {
        match self.inner {
            Inner::Table(_) => "table",
            Inner::OnDemand(_) => "on_demand",
        }
    }
    /// Is the table a memory map of its file?
    #[getter]
    fn mapped(&self) -> bool {
        matches!(&self.inner, Inner::Table(u) if u.is_mapped())
    }
    #[getter]
    fn delta_m(&self) -> f64 {
        match &self.inner {
            Inner::Table(u) => u.delta_m(),
            Inner::OnDemand(o) => o.delta_m(),
        }
    }
    #[getter]
    fn fingerprint(&self) -> String {
        self.fingerprint.clone()
    }
    /// Rows of the table (on demand: rows computed so far).
    #[getter]
    fn n_rows(&self) -> usize {
        match &self.inner {
            Inner::Table(u) => u.n_rows(),
            Inner::OnDemand(o) => o.n_rows(),
        }
    }
    /// Sources with rows (on demand: sources computed so far).
    #[getter]
    fn n_sources(&self) -> usize {
        match &self.inner {
            Inner::Table(u) => u.n_nodes(),
            Inner::OnDemand(o) => o.n_sources(),
        }
    }
    #[getter]
    fn n_nodes(&self) -> usize {
        match &self.inner {
            Inner::Table(u) => u.n_nodes(),
            Inner::OnDemand(o) => o.n_nodes(),
        }
    }
    /// Bytes of the table (its file size when mapped) or of the rows computed so far.
    #[getter]
    fn memory_bytes(&self) -> usize {
        match &self.inner {
            Inner::Table(u) => u.memory_bytes(),
            Inner::OnDemand(o) => o.memory_bytes(),
        }
    }

    /// `(distance, last segment)` of the shortest path between two nodes, or None beyond delta_m.
    fn get(&self, source: u32, target: u32) -> Option<(f64, u32)> {
        self.routes()
            .get(&self.graph, source, target)
            .map(|r| (r.dist, r.prev_edge))
    }

    /// Dense segment indices of the shortest path from node `source` to node `target`, or None.
    fn path(&self, network: &Network, source: u32, target: u32) -> PyResult<Option<Vec<u32>>> {
        let g = network.graph();
        if !self.routes().fits(g) {
            return Err(CoreError(Error::new(
                ErrorKind::Mismatch,
                "this UBODT belongs to another network",
            ))
            .into());
        }
        let mut out = Vec::new();
        Ok(self
            .routes()
            .path(g, source, target, &mut out)
            .then_some(out))
    }

    fn __repr__(&self) -> String {
        format!(
            "Ubodt(mode={:?}, n_nodes={}, n_rows={}, delta_m={}, fingerprint={:?})",
            self.mode(),
            self.n_nodes(),
            self.n_rows(),
            self.delta_m(),
            self.fingerprint
        )
    }
}

impl Ubodt {
    fn routes(&self) -> Routes<'_> {
        self.inner.routes()
    }
}

#[derive(Default)]
struct Columns {
    piece_trip: Vec<u32>,
    piece_end: Vec<u8>,
    piece_point_offsets: Vec<u64>,
    piece_cpath_offsets: Vec<u64>,
    point_index: Vec<u32>,
    opath: Vec<u32>,
    offset: Vec<f64>,
    dist: Vec<f64>,
    ep: Vec<f64>,
    tp: Vec<f64>,
    cpath_index: Vec<u32>,
    cpath: Vec<u32>,
    status: Vec<u8>,
}

impl Columns {
    fn push(&mut self, trip: u32, r: MatchResult) {
        self.status.extend(r.status.iter().map(|&s| s as u8));
        for p in r.pieces {
            self.piece_trip.push(trip);
            self.piece_end.push(p.end as u8);
            self.point_index.extend_from_slice(&p.points);
            self.opath.extend_from_slice(&p.opath);
            self.offset.extend_from_slice(&p.offset);
            self.dist.extend_from_slice(&p.dist);
            self.ep.extend_from_slice(&p.ep);
            self.tp.extend_from_slice(&p.tp);
            self.cpath_index.extend_from_slice(&p.cpath_index);
            self.cpath.extend_from_slice(&p.cpath);
            self.piece_point_offsets.push(self.opath.len() as u64);
            self.piece_cpath_offsets.push(self.cpath.len() as u64);
        }
    }
}

/// A min-cost search stops once the candidates of the next fix are settled and the costs
/// reach this many times the last one's, so that its row also answers later requests of the
/// same source a little further away (measured on the T-Drive benchmarks, docs/benchmarks.md).
const ROUTE_SEARCH_SLACK: f64 = 1.25;

/// Match a batch of trajectories (trajectory `i` is `offsets[i]:offsets[i + 1]` of the
/// columns). Returns a dict of flat numpy arrays; see `roadpred.matching` for their meaning.
#[pyfunction]
#[pyo3(signature = (
    network, ubodt, x, y, offsets, t = None, *, options, route_cache_bytes, threads,
    progress = None, chunk
))]
#[allow(clippy::too_many_arguments)]
fn match_batch<'py>(
    py: Python<'py>,
    network: &Network,
    ubodt: &Ubodt,
    x: PyReadonlyArray1<'py, f64>,
    y: PyReadonlyArray1<'py, f64>,
    offsets: PyReadonlyArray1<'py, u64>,
    t: Option<PyReadonlyArray1<'py, f64>>,
    options: &Bound<'py, PyDict>,
    route_cache_bytes: usize,
    threads: usize,
    progress: Option<Bound<'py, PyAny>>,
    chunk: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let options = MatchOptions::from_dict(options)?;
    let cfg = options.config();
    let (g, idx) = (network.graph().clone(), network.index().clone());
    let speeds = options.road_speeds()?;
    let mut matcher = Matcher::new(&g, &idx, ubodt.routes(), cfg).map_err(CoreError)?;
    if let Some(v) = speeds {
        matcher = matcher.with_road_speeds(v).map_err(CoreError)?;
    }
    // Without the shared rows, each search runs to its bound: the matcher before issue 13.
    let stop = if route_cache_bytes > 0 {
        Stop::Targets {
            at_least: 0.0,
            slack: ROUTE_SEARCH_SLACK,
        }
    } else {
        Stop::Bound
    };
    let matcher = matcher.with_route_cache(route_cache_bytes, stop);
    let x = x.as_slice()?;
    let y = y.as_slice()?;
    let t = match &t {
        Some(t) => Some(t.as_slice()?),
        None => None,
    };
    let offsets: Vec<usize> = offsets.as_slice()?.iter().map(|&o| o as usize).collect();
    // Check the whole batch once, before the first chunk runs.
    check_batch(x, y, t, &offsets).map_err(CoreError)?;
    let pool = pool(threads)?;
    let n_traj = offsets.len().saturating_sub(1);
    let chunk = chunk.max(1);
    let mut cols = Columns {
        piece_point_offsets: vec![0],
        piece_cpath_offsets: vec![0],
        ..Default::default()
    };
    let mut start = 0;
    while start < n_traj {
        let end = (start + chunk).min(n_traj);
        let (a, b) = (offsets[start], offsets[end]);
        let sub: Vec<usize> = offsets[start..=end].iter().map(|&o| o - a).collect();
        let (xs, ys, ts) = (&x[a..b], &y[a..b], t.map(|t| &t[a..b]));
        let results = py
            .allow_threads(|| pool.install(|| matcher.match_batch(xs, ys, ts, &sub)))
            .map_err(CoreError)?;
        for (i, r) in results.into_iter().enumerate() {
            cols.push((start + i) as u32, r);
        }
        start = end;
        if let Some(cb) = &progress {
            cb.call1((end,))?;
        }
        py.check_signals()?;
    }
    let d = PyDict::new(py);
    d.set_item("piece_trip", cols.piece_trip.into_pyarray(py))?;
    d.set_item("piece_end", cols.piece_end.into_pyarray(py))?;
    d.set_item(
        "piece_point_offsets",
        cols.piece_point_offsets.into_pyarray(py),
    )?;
    d.set_item(
        "piece_cpath_offsets",
        cols.piece_cpath_offsets.into_pyarray(py),
    )?;
    d.set_item("point_index", cols.point_index.into_pyarray(py))?;
    d.set_item("opath", cols.opath.into_pyarray(py))?;
    d.set_item("offset", cols.offset.into_pyarray(py))?;
    d.set_item("dist", cols.dist.into_pyarray(py))?;
    d.set_item("ep", cols.ep.into_pyarray(py))?;
    d.set_item("tp", cols.tp.into_pyarray(py))?;
    d.set_item("cpath_index", cols.cpath_index.into_pyarray(py))?;
    d.set_item("cpath", cols.cpath.into_pyarray(py))?;
    d.set_item("status", cols.status.into_pyarray(py))?;
    let [lookups, hits, searches, settled, evictions, fallback_lookups, fallback_hits, turn_lookups, turn_searches, turn_settled, turn_bounds, turn_bound_settled] =
        matcher.route_stats();
    let stats = PyDict::new(py);
    stats.set_item("lookups", lookups)?;
    stats.set_item("hits", hits)?;
    stats.set_item("searches", searches)?;
    stats.set_item("settled", settled)?;
    stats.set_item("evictions", evictions)?;
    stats.set_item("fallback_lookups", fallback_lookups)?;
    stats.set_item("fallback_hits", fallback_hits)?;
    stats.set_item("turn_lookups", turn_lookups)?;
    stats.set_item("turn_searches", turn_searches)?;
    stats.set_item("turn_settled", turn_settled)?;
    stats.set_item("turn_bounds", turn_bounds)?;
    stats.set_item("turn_bound_settled", turn_bound_settled)?;
    d.set_item("route_stats", stats)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Ubodt>()?;
    m.add_function(wrap_pyfunction!(match_batch, m)?)?;
    Ok(())
}
