//! The matcher's options as they cross the boundary: one dict (`options=`) read into one
//! struct, converted once into the core's `MatchConfig`. The batch call (`match_batch`) and
//! the online matcher (`OnlineMatcher`) both take it, so an option is added here, in the core,
//! in `roadpred.matching.core_match_options` and in the `_core.pyi` TypedDict; a key missing
//! from the dict, or one this struct does not know, is an error, so the two sides cannot drift
//! apart silently. The values are checked by the core (`Matcher::new`), whose messages name
//! the option.

use numpy::PyReadonlyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use roadpred_core::fmm::{MatchConfig, Scoring};

/// Define the options struct and the list of its field names (the dict's keys) from one list.
macro_rules! match_options {
    ($($name:ident: $ty:ty),* $(,)?) => {
        /// Every option of the matcher (metres, m/s, seconds; see
        /// `roadpred_core::fmm::MatchConfig` and `Scoring` for their meaning) and the road
        /// speeds (m/s per segment) that some of the transition terms need.
        #[derive(FromPyObject)]
        #[pyo3(from_item_all)]
        pub(crate) struct MatchOptions<'py> {
            $(pub(crate) $name: $ty,)*
        }

        /// The keys of the options dict, in the order of the struct's fields.
        pub(crate) const MATCH_OPTIONS: &[&str] = &[$(stringify!($name)),*];
    };
}

match_options! {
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
    min_step_m: f64,
    road_speed_mps: Option<PyReadonlyArray1<'py, f64>>,
}

impl<'py> MatchOptions<'py> {
    /// Read the options dict: every key of [`MATCH_OPTIONS`], and no other.
    pub(crate) fn from_dict(d: &Bound<'py, PyDict>) -> PyResult<Self> {
        for key in d.keys() {
            let name: String = key.extract()?;
            if !MATCH_OPTIONS.contains(&name.as_str()) {
                return Err(PyValueError::new_err(format!(
                    "unknown matcher option '{name}' (the core knows: {})",
                    MATCH_OPTIONS.join(", ")
                )));
            }
        }
        if let Some(missing) = MATCH_OPTIONS
            .iter()
            .find(|n| !d.contains(**n).unwrap_or(false))
        {
            return Err(PyValueError::new_err(format!(
                "matcher option '{missing}' is missing from the options"
            )));
        }
        d.extract()
    }

    /// The core's configuration of these options.
    pub(crate) fn config(&self) -> MatchConfig {
        MatchConfig {
            k: self.k,
            radius_m: self.radius_m,
            gps_error_m: self.gps_error_m,
            reverse_tolerance_m: self.reverse_tolerance_m,
            max_speed_mps: self.max_speed_mps,
            fallback_delta_m: self.fallback_delta_m,
            scoring: Scoring {
                transition_beta_m: self.transition_beta_m,
                heading_weight: self.heading_weight,
                uturn_penalty: self.uturn_penalty,
                speed_weight: self.speed_weight,
                route_time_weight: self.route_time_weight,
                route_time_min_gap_m: self.route_time_min_gap_m,
                transition_beta_gap: self.transition_beta_gap,
                transition_beta_min_gap_m: self.transition_beta_min_gap_m,
                transition_beta_max_gap_m: self.transition_beta_max_gap_m,
                transition_beta_min_dt_s: self.transition_beta_min_dt_s,
                transition_beta_per_s: self.transition_beta_per_s,
                heading_max_gap_m: self.heading_max_gap_m,
                class_prior_weight: self.class_prior_weight,
                sparse_k: self.sparse_k,
                sparse_radius_m: self.sparse_radius_m,
                sparse_gap_m: self.sparse_gap_m,
                turn_cost_m: self.turn_cost_m,
                posterior_temperature: self.posterior_temperature,
                emission_huber_m: self.emission_huber_m,
                junction_penalty: self.junction_penalty,
                route_shape_weight: self.route_shape_weight,
                min_step_m: self.min_step_m,
            },
        }
    }

    /// The road speeds, when given.
    pub(crate) fn road_speeds(&self) -> PyResult<Option<&[f64]>> {
        match &self.road_speed_mps {
            Some(v) => Ok(Some(v.as_slice()?)),
            None => Ok(None),
        }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("MATCH_OPTIONS", PyTuple::new(m.py(), MATCH_OPTIONS)?)?;
    Ok(())
}
