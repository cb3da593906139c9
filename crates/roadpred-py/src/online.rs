//! Binding of the online matcher: an `OnlineMatcher` handle (network, UBODT, options) that
//! opens `OnlineSession`s, one per vehicle, each fed one or more fixes per call.

use std::sync::Arc;

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::matching::{Inner as Rows, Ubodt};
use crate::{CoreError, Network};
use roadpred_core::fmm::{MatchConfig, Matcher, Piece, Scoring};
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
    #[pyo3(signature = (
        network, ubodt, *, k, radius_m, gps_error_m, reverse_tolerance_m, max_speed_mps,
        fallback_delta_m, transition_beta_m, heading_weight, uturn_penalty, speed_weight,
        route_time_weight, route_time_min_gap_m, transition_beta_gap,
        transition_beta_min_gap_m, transition_beta_max_gap_m, transition_beta_min_dt_s, transition_beta_per_s,
        heading_max_gap_m,
        class_prior_weight, sparse_k, sparse_radius_m, sparse_gap_m, turn_cost_m,
        posterior_temperature, emission_huber_m, junction_penalty, route_shape_weight, road_speed_mps,
        lag, keep_segments
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        network: &Network,
        ubodt: &Ubodt,
        k: usize,
        radius_m: f64,
        gps_error_m: f64,
        reverse_tolerance_m: f64,
        max_speed_mps: f64,
        fallback_delta_m: f64,
        transition_beta_m: f64,
        heading_weight: f64,
        uturn_penalty: f64,
        speed_weight: f64,
        route_time_weight: f64,
        route_time_min_gap_m: f64,
        transition_beta_gap: f64,
        transition_beta_min_gap_m: f64,
        transition_beta_max_gap_m: f64,
        transition_beta_min_dt_s: f64,
        transition_beta_per_s: f64,
        heading_max_gap_m: f64,
        class_prior_weight: f64,
        sparse_k: usize,
        sparse_radius_m: f64,
        sparse_gap_m: f64,
        turn_cost_m: f64,
        posterior_temperature: f64,
        emission_huber_m: f64,
        junction_penalty: f64,
        route_shape_weight: f64,
        road_speed_mps: Option<PyReadonlyArray1<'_, f64>>,
        lag: usize,
        keep_segments: usize,
    ) -> PyResult<Self> {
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
            cfg: MatchConfig {
                k,
                radius_m,
                gps_error_m,
                reverse_tolerance_m,
                max_speed_mps,
                fallback_delta_m,
                // The batch matcher's transition model (the same Viterbi step).
                scoring: Scoring {
                    transition_beta_m,
                    heading_weight,
                    uturn_penalty,
                    speed_weight,
                    route_time_weight,
                    route_time_min_gap_m,
                    transition_beta_gap,
                    transition_beta_min_gap_m,
                    transition_beta_max_gap_m,
                    transition_beta_min_dt_s,
                    transition_beta_per_s,
                    heading_max_gap_m,
                    class_prior_weight,
                    sparse_k,
                    sparse_radius_m,
                    sparse_gap_m,
                    turn_cost_m,
                    posterior_temperature: 0.0,
                    emission_huber_m,
                    junction_penalty,
                    route_shape_weight,
                },
            },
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
        if let Some(v) = &road_speed_mps {
            let v = v.as_slice()?;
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
