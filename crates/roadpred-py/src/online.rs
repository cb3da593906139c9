//! Binding of the online matcher: an `OnlineMatcher` handle (network, UBODT, options) that
//! opens `OnlineSession`s, one per vehicle, each fed one or more fixes per call.

use std::sync::Arc;

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::matching::{Inner as Rows, Ubodt};
use crate::options::MatchOptions;
use crate::{CoreError, Network};
use roadpred_core::fmm::{MatchConfig, Matcher, Piece};
use roadpred_core::graph::Graph;
use roadpred_core::online::{OnlineConfig, OnlineMatch};
use roadpred_core::spatial::SegmentIndex;

struct Inner {
    graph: Arc<Graph>,
    index: Arc<SegmentIndex>,
    ubodt: Rows,
    cfg: MatchConfig,
    online: OnlineConfig,
    /// Road speeds (checked) and the route costs derived from them, when given.
    speeds: Option<(Vec<f64>, Option<Vec<f64>>)>,
}

impl Inner {
    /// The matcher of one call (cheap: the speeds were checked and the costs derived once).
    fn matcher(&self) -> Matcher<'_> {
        let m = Matcher::new(
            &self.graph,
            &self.index,
            self.ubodt.routes(),
            self.cfg.clone(),
        )
        .expect("validated when the OnlineMatcher was made");
        match &self.speeds {
            Some((v, costs)) => m.with_checked_speeds(v, costs.as_deref()),
            None => m,
        }
    }
}

/// The options of online matching over one network; opens one session per vehicle.
#[pyclass(frozen, module = "roadpred._core")]
pub struct OnlineMatcher {
    inner: Arc<Inner>,
}

#[pymethods]
impl OnlineMatcher {
    #[new]
    #[pyo3(signature = (network, ubodt, *, options, lag, keep_segments))]
    fn new(
        network: &Network,
        ubodt: &Ubodt,
        options: &Bound<'_, PyDict>,
        lag: usize,
        keep_segments: usize,
    ) -> PyResult<Self> {
        let options = MatchOptions::from_dict(options)?;
        let posterior_temperature = options.posterior_temperature;
        if posterior_temperature != 0.0 {
            return Err(PyValueError::new_err(format!(
                "posterior_temperature = {posterior_temperature} is invalid here: posterior \
                 decoding needs the whole trip (batch matching only); an online session decodes \
                 with Viterbi, so set it to 0"
            )));
        }
        let mut inner = Inner {
            graph: network.graph().clone(),
            index: network.index().clone(),
            ubodt: ubodt.inner().clone(),
            // The batch matcher's configuration (the same Viterbi step).
            cfg: options.config(),
            online: OnlineConfig { lag, keep_segments },
            speeds: None,
        };
        let m = Matcher::new(
            &inner.graph,
            &inner.index,
            inner.ubodt.routes(),
            inner.cfg.clone(),
        )
        .map_err(CoreError)?;
        if let Some(v) = options.road_speeds()? {
            let m = m.with_road_speeds(v).map_err(CoreError)?;
            let costs = m.route_costs().map(<[f64]>::to_vec);
            inner.speeds = Some((v.to_vec(), costs));
        }
        inner.online.validate().map_err(CoreError)?;
        Ok(Self {
            inner: Arc::new(inner),
        })
    }

    /// A new, empty session (one vehicle).
    fn session(&self) -> PyResult<OnlineSession> {
        let state = OnlineMatch::new(self.inner.online.clone()).map_err(CoreError)?;
        Ok(OnlineSession {
            inner: self.inner.clone(),
            state,
        })
    }

    #[getter]
    fn lag(&self) -> usize {
        self.inner.online.lag
    }

    fn __repr__(&self) -> String {
        format!(
            "OnlineMatcher(lag={}, keep_segments={}, k={})",
            self.inner.online.lag, self.inner.online.keep_segments, self.inner.cfg.k
        )
    }
}

/// The online matching state of one vehicle.
#[pyclass(module = "roadpred._core")]
pub struct OnlineSession {
    inner: Arc<Inner>,
    state: OnlineMatch,
}

fn pieces_dict<'py>(py: Python<'py>, pieces: Vec<Piece>) -> PyResult<Bound<'py, PyDict>> {
    let (mut end, mut p_off, mut c_off) = (Vec::new(), vec![0u64], vec![0u64]);
    let (mut points, mut opath, mut offset, mut cpath, mut cpath_index) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for p in pieces {
        end.push(p.end as u8);
        points.extend_from_slice(&p.points);
        opath.extend_from_slice(&p.opath);
        offset.extend_from_slice(&p.offset);
        cpath_index.extend_from_slice(&p.cpath_index);
        cpath.extend_from_slice(&p.cpath);
        p_off.push(opath.len() as u64);
        c_off.push(cpath.len() as u64);
    }
    let d = PyDict::new(py);
    d.set_item("piece_end", end.into_pyarray(py))?;
    d.set_item("piece_point_offsets", p_off.into_pyarray(py))?;
    d.set_item("piece_cpath_offsets", c_off.into_pyarray(py))?;
    d.set_item("point_index", points.into_pyarray(py))?;
    d.set_item("opath", opath.into_pyarray(py))?;
    d.set_item("offset", offset.into_pyarray(py))?;
    d.set_item("cpath_index", cpath_index.into_pyarray(py))?;
    d.set_item("cpath", cpath.into_pyarray(py))?;
    Ok(d)
}

#[pymethods]
impl OnlineSession {
    /// Feed fixes in order (metric coordinates, optional times in seconds): one Viterbi step
    /// each. Returns the status code of each fix (as `match_batch`'s `status`).
    #[pyo3(signature = (x, y, t = None))]
    fn push<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        y: PyReadonlyArray1<'py, f64>,
        t: Option<PyReadonlyArray1<'py, f64>>,
    ) -> PyResult<Bound<'py, PyArray1<u8>>> {
        let (x, y) = (x.as_slice()?, y.as_slice()?);
        let t = match &t {
            Some(t) => Some(t.as_slice()?),
            None => None,
        };
        if y.len() != x.len() || t.is_some_and(|t| t.len() != x.len()) {
            return Err(PyValueError::new_err(format!(
                "x, y and t must have the same length (got {}, {}, {})",
                x.len(),
                y.len(),
                t.map_or(x.len(), |t| t.len())
            )));
        }
        let (inner, state) = (&self.inner, &mut self.state);
        let status: Vec<u8> = py.allow_threads(|| {
            let m = inner.matcher();
            (0..x.len())
                .map(|i| state.push(&m, x[i], y[i], t.map(|t| t[i])) as u8)
                .collect()
        });
        Ok(status.into_pyarray(py))
    }

    /// `(cpath, n_decided)`: the current piece's segments (decided ones first, then the
    /// tentative tail of the best path through the window).
    fn current<'py>(&mut self, py: Python<'py>) -> (Bound<'py, PyArray1<u32>>, usize) {
        let m = self.inner.matcher();
        let (cpath, decided) = self.state.current(&m);
        (cpath.into_pyarray(py), decided)
    }

    /// Decide every fix and return all pieces as flat columns (as `match_batch`, one trip);
    /// the session is then empty.
    fn finish<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let m = self.inner.matcher();
        let pieces = self.state.finish(&m);
        pieces_dict(py, pieces)
    }

    #[getter]
    fn n_points(&self) -> u32 {
        self.state.n_points()
    }

    #[getter]
    fn forced(&self) -> u64 {
        self.state.forced()
    }

    #[getter]
    fn window_len(&self) -> usize {
        self.state.window_len()
    }

    fn __repr__(&self) -> String {
        format!(
            "OnlineSession(n_points={}, window_len={}, forced={})",
            self.state.n_points(),
            self.state.window_len(),
            self.state.forced()
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<OnlineMatcher>()?;
    m.add_class::<OnlineSession>()?;
    Ok(())
}
