//! Fast Map Matching (Yang & Gidofalvi 2018): an HMM over candidate road positions, with
//! network distances taken from a precomputed [`Ubodt`](crate::ubodt::Ubodt)
//! or from on-demand rows ([`OnDemand`](crate::ubodt::OnDemand)), both as [`Routes`].
//!
//! For each GPS point the `k` nearest segments within `radius_m` are candidates. Emission is a
//! Gaussian of the point-to-segment distance, `exp(-0.5 (d / gps_error_m)^2)`; transition between
//! consecutive candidates is `min(1, euclid / network)`, the network distance being the rest of
//! the first segment, the UBODT distance between the two intersections and the start of the
//! second segment (or the offset difference for a forward move on one segment). Viterbi runs in
//! log space; `cpath` is rebuilt through the UBODT's shortest-path links.
//!
//! Beyond FMM: a point without candidates (or with bad coordinates or times) is skipped and
//! reported; a break (no finite transition into a point) ends the current piece and starts a
//! new one instead of failing the trajectory; an optional bounded on-the-fly Dijkstra fills pairs
//! that the UBODT lacks when a break would happen otherwise; an optional speed bound rejects
//! transitions faster than `max_speed_mps` given timestamps. A batch of trajectories runs in parallel
//! (rayon) and the result does not depend on the number of threads.

use std::borrow::Cow;
use std::collections::HashMap;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::{Arc, OnceLock};

use rayon::prelude::*;

use crate::error::{Error, ErrorKind, Result};
use crate::graph::Graph;
use crate::route_cost::{CostCache, CostDijkstra, CostRows, CostStats, Stop};
use crate::spatial::{Candidate, SegmentIndex};
use crate::turn_route::{self, TurnRows};
use crate::ubodt::{Dijkstra, Routes, Settled};

/// Matching parameters, in the network's metric units (metres) and seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchConfig {
    /// Number of candidate segments per point.
    pub k: usize,
    /// Search radius_m around each point.
    pub radius_m: f64,
    /// Standard deviation of the GPS error (emission).
    pub gps_error_m: f64,
    /// Backward move on one segment (distance along it) read as GPS jitter, not as a U-turn;
    /// outside FMM-exact scoring it costs what the emission charges for that much noise.
    pub reverse_tolerance_m: f64,
    /// Reject transitions implying a network speed above this (m/s); 0 disables the bound.
    /// Used only when timestamps are given.
    pub max_speed_mps: f64,
    /// Bound of the on-the-fly Dijkstra used for pairs missing from the UBODT when a break
    /// would happen otherwise; 0 disables it.
    pub fallback_delta_m: f64,
    /// Transition model beyond FMM (every field 0 = off; all off = FMM-exact).
    pub scoring: Scoring,
}

/// The terms that FMM leaves out of its transition/emission scores, each a log-probability
/// added to a transition (or to a candidate) and each off at 0. See [`Scoring::is_fmm`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Scoring {
    /// Newson & Krumm (2009): the transition is `exp(-|network - euclid| / beta)` instead of
    /// FMM's `min(1, euclid / network)`; 0 keeps FMM's ratio.
    pub transition_beta_m: f64,
    /// Heading agreement: `heading_weight * (cos(angle) - 1)` between the displacement of two
    /// consecutive fixes (when longer than `gps_error_m`) and the direction of the candidate's
    /// segment at its offset (as ST-Matching's and IVMM's direction terms).
    pub heading_weight: f64,
    /// Log penalty of a U-turn: a transition onto the reverse of the segment, a backward move
    /// on one segment beyond `reverse_tolerance_m` (FMM explains it by a loop), or a route that
    /// arrives by the reverse of the target segment.
    pub uturn_penalty: f64,
    /// Time plausibility (ST-Matching's temporal term, made soft): with timestamps and road
    /// speeds, `-speed_weight * (v / v_road - 1)^2` when the implied network speed `v` exceeds
    /// the faster road speed `v_road` of the two candidates' segments.
    pub speed_weight: f64,
    /// Route cost as a mix of distance and travel time (fastmm's FASTEST mode, Valhalla's
    /// costing): segment `e` costs `length * ((1 - w) + w * v_max / v_e)`, `v_max` the fastest
    /// road speed, so routes follow arterials; routes come from an on-demand bounded Dijkstra
    /// ([`crate::route_cost`]) and the transition scores their cost in place of the distance.
    /// Needs road speeds ([`Matcher::with_road_speeds`]); 0 = distance (the UBODT).
    pub route_time_weight: f64,
    /// The min-cost routes of `route_time_weight` are used only between fixes at least this
    /// far apart (straight line): at dense rates the route is a segment or two, and a time
    /// cost would only act as a road-class prior on the candidates.
    pub route_time_min_gap_m: f64,
    /// Newson & Krumm's beta scaled with the gap: `beta = max(transition_beta_m,
    /// transition_beta_gap * straight)` (their fitted beta grows with the sampling interval, so
    /// one fixed beta suits one rate only); 0 = the fixed `transition_beta_m`.
    pub transition_beta_gap: f64,
    /// Newson & Krumm's transition (`transition_beta_m`, `transition_beta_gap`) only between
    /// fixes at least this far apart (straight line, m); closer fixes keep FMM's ratio (a beta
    /// fitted to sparse fixes overrules the emission between dense ones). 0 = every gap.
    pub transition_beta_min_gap_m: f64,
    /// ... and only between fixes less than this far apart (m; 0 = no limit): between far
    /// fixes the turn-priced routes and their scores may do better without it.
    pub transition_beta_max_gap_m: f64,
    /// ... and only between fixes at least this many seconds apart (timestamps needed: untimed
    /// fixes keep FMM's ratio; 0 = no time gate). A sparse beta suits sparse sampling, and
    /// only the timestamps tell a slow car between sparse fixes (a short gap, a long time:
    /// where Newson & Krumm's transition pays) from a dense trace (a short gap, a short
    /// time: where it overrules the emission).
    pub transition_beta_min_dt_s: f64,
    /// Newson & Krumm's beta grown with the time between the fixes: `beta = max(
    /// transition_beta_m, transition_beta_gap * straight, transition_beta_per_s * dt)` (m per
    /// second; their fitted beta grows with the sampling interval). Untimed fixes keep the
    /// other two; 0 = off.
    pub transition_beta_per_s: f64,
    /// The heading term acts only between fixes at most this far apart (straight line, m);
    /// beyond it the direction of the displacement says little about the road at either
    /// fix. 0 = every gap.
    pub heading_max_gap_m: f64,
    /// Road-class prior on each candidate (given road speeds): `class_prior_weight *
    /// ln(v_road / v_max)`, so that of two equally near roads the faster (the arterial) is
    /// preferred; 0 = off.
    pub class_prior_weight: f64,
    /// Adaptive candidates: a fix at least [`Self::sparse_gap_m`] from the previous kept fix
    /// gets `max(k, sparse_k)` candidates (the route between far fixes can leave either on
    /// more roads than the few nearest); 0 = always `k`.
    pub sparse_k: usize,
    /// Adaptive candidates: such a fix is searched within `max(radius_m, sparse_radius_m)`;
    /// 0 = `radius_m`.
    pub sparse_radius_m: f64,
    /// The straight-line gap from the previous kept fix beyond which `sparse_k` and
    /// `sparse_radius_m` apply (0 = every fix but the first).
    pub sparse_gap_m: f64,
    /// Turn cost along the route (Valhalla / Barefoot-style): between fixes at least
    /// `route_time_min_gap_m` apart, routes come from an edge-based search
    /// ([`crate::turn_route`]) that adds this many metres (cost units) per radian of heading
    /// change at every junction, so that of two routes of similar length the straighter is
    /// taken and scored; 0 = off.
    pub turn_cost_m: f64,
    /// Posterior decoding (forward-backward, Rabiner 1989; Barefoot's filter sums over
    /// predecessors the same way): after the Viterbi pass, a forward-backward pass over the
    /// same lattice gives each pair of consecutive candidates its posterior probability from
    /// the fixes on both sides, and the matched path is the one of the highest summed log
    /// pairwise posterior: Viterbi's path score plus the log posterior of each inner fix's
    /// candidate (the path with the most expected right transitions). The log probabilities
    /// are divided by this temperature first (1 = the model's posterior; towards 0 the path
    /// tends to Viterbi's). Batch matching only: it needs the whole trajectory. 0 = Viterbi.
    pub posterior_temperature: f64,
    /// Robust emission (Huber 1964): a candidate `d` metres from its fix scores the Gaussian
    /// `-0.5 (d / gps_error_m)^2` up to `d = emission_huber_m`, and beyond it the Gaussian's
    /// tangent there (linear in `d`), so that a fix far from every road (multipath, a road
    /// missing from the map) does not decide on its own between candidates 100 and 150 m from
    /// it, and the routes through them do. 0 = the Gaussian everywhere (FMM's).
    pub emission_huber_m: f64,
    /// Fewer, longer links (the issue's "fewer, longer links when the fixes are far apart"):
    /// a log penalty per junction a route passes, a junction being the end of a segment with at
    /// least two successors other than its U-turn (a node where the route could have gone
    /// another way; merges and pass-through splits do not count). Of two routes of equal length
    /// between parallel roads, the one along fewer junctions (the through road, not its service
    /// road) then scores higher. Only on the turn-priced and min-cost routes (fixes at least
    /// `route_time_min_gap_m` apart), whose route is known when the pair is scored; 0 = off.
    pub junction_penalty: f64,
    /// Route shape (IVMM's and ST-Matching's spatial analysis, made a soft term): a log penalty
    /// of `route_shape_weight * lateral / straight`, `lateral` the farthest a route's vertices
    /// stray from the straight line between its two candidates and `straight` the distance
    /// between the fixes, so that of two routes between far fixes the one that keeps to the
    /// line between them scores higher, whatever their lengths. Only on the turn-priced and
    /// min-cost routes (fixes at least `route_time_min_gap_m` apart); 0 = off.
    pub route_shape_weight: f64,
    /// Thinning (Newson & Krumm 2009 drop every fix within two GPS sigmas of the last one
    /// kept): a fix less than this far (straight line) from the previous kept fix is not
    /// matched (status [`PointStatus::Thinned`]). At dense rates such a fix adds no route
    /// choice, only the chance that its noise reads as a backward move, a loop round the block
    /// or a U-turn (a car standing or crawling among noisy fixes). The batch and the online
    /// matcher thin alike (the reference is the previous *kept* fix, so a standing car keeps
    /// one fix until it has moved this far). 0 = every fix is matched.
    pub min_step_m: f64,
    /// Candidates as the `k` nearest *roads* (and `sparse_k` beyond its gap): the two
    /// directed segments of a two-way street (each other's reverse twin, as for the U-turn
    /// penalty) take one slot and both are kept, so a fix beside two-way side streets still
    /// gets the farther road `k` one-way segments would crowd out (Kubicka track 43 at 1 Hz:
    /// four two-way roads took the eight slots, the motorway 18 m away was the ninth). A fix
    /// then has up to `2 k` candidates. Off = the `k` nearest segments (FMM's).
    pub k_roads: bool,
}

impl Scoring {
    /// True when every term is off (whatever `route_time_min_gap_m`, whatever the decoder:
    /// `posterior_temperature`, and whatever the thinning: `min_step_m`, which chooses the
    /// fixes, not their scores): the matcher then scores exactly as FMM.
    pub fn is_fmm(&self) -> bool {
        Self {
            min_step_m: 0.0,
            route_time_min_gap_m: 0.0,
            heading_max_gap_m: 0.0,
            sparse_gap_m: 0.0,
            transition_beta_min_gap_m: 0.0,
            transition_beta_max_gap_m: 0.0,
            transition_beta_min_dt_s: 0.0,
            posterior_temperature: 0.0,
            ..*self
        } == Self::default()
    }

    /// Newson & Krumm's beta for fixes `eu` apart and `dt` seconds apart (0 = unknown); 0 =
    /// FMM's ratio.
    fn beta(&self, eu: f64, dt: f64) -> f64 {
        let max = self.transition_beta_max_gap_m;
        if eu < self.transition_beta_min_gap_m
            || (max > 0.0 && eu >= max)
            || (self.transition_beta_min_dt_s > 0.0 && dt < self.transition_beta_min_dt_s)
        {
            return 0.0;
        }
        self.transition_beta_m
            .max(self.transition_beta_gap * eu)
            .max(self.transition_beta_per_s * dt)
    }
}

impl MatchConfig {
    /// Check every field; the error names the field and its value.
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &str, v: f64, rule: &str| {
            Err(Error::new(
                ErrorKind::InvalidValue,
                format!("{name} = {v} is invalid: {rule}"),
            ))
        };
        if self.k == 0 || self.k > 1024 {
            return bad("k", self.k as f64, "must be between 1 and 1024");
        }
        if self.scoring.sparse_k > 1024 {
            return bad(
                "sparse_k",
                self.scoring.sparse_k as f64,
                "must be between 0 (off) and 1024",
            );
        }
        // (field, value, zero allowed, rule)
        let distances = [
            (
                "radius_m",
                self.radius_m,
                false,
                "must be a positive distance",
            ),
            (
                "gps_error_m",
                self.gps_error_m,
                false,
                "must be a positive distance",
            ),
            (
                "reverse_tolerance_m",
                self.reverse_tolerance_m,
                true,
                "must be >= 0",
            ),
            (
                "max_speed_mps",
                self.max_speed_mps,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "fallback_delta_m",
                self.fallback_delta_m,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "transition_beta_m",
                self.scoring.transition_beta_m,
                true,
                "must be >= 0 (0 = FMM's ratio)",
            ),
            (
                "heading_weight",
                self.scoring.heading_weight,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "uturn_penalty",
                self.scoring.uturn_penalty,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "speed_weight",
                self.scoring.speed_weight,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "route_time_min_gap_m",
                self.scoring.route_time_min_gap_m,
                true,
                "must be >= 0",
            ),
            (
                "transition_beta_gap",
                self.scoring.transition_beta_gap,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "heading_max_gap_m",
                self.scoring.heading_max_gap_m,
                true,
                "must be >= 0 (0 = every gap)",
            ),
            (
                "class_prior_weight",
                self.scoring.class_prior_weight,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "sparse_radius_m",
                self.scoring.sparse_radius_m,
                true,
                "must be >= 0 (0 = radius_m)",
            ),
            (
                "sparse_gap_m",
                self.scoring.sparse_gap_m,
                true,
                "must be >= 0",
            ),
            (
                "turn_cost_m",
                self.scoring.turn_cost_m,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "transition_beta_min_gap_m",
                self.scoring.transition_beta_min_gap_m,
                true,
                "must be >= 0 (0 = every gap)",
            ),
            (
                "transition_beta_max_gap_m",
                self.scoring.transition_beta_max_gap_m,
                true,
                "must be >= 0 (0 = no limit)",
            ),
            (
                "transition_beta_min_dt_s",
                self.scoring.transition_beta_min_dt_s,
                true,
                "must be >= 0 (0 = no time gate)",
            ),
            (
                "posterior_temperature",
                self.scoring.posterior_temperature,
                true,
                "must be >= 0 (0 = Viterbi)",
            ),
            (
                "transition_beta_per_s",
                self.scoring.transition_beta_per_s,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "emission_huber_m",
                self.scoring.emission_huber_m,
                true,
                "must be >= 0 (0 = Gaussian)",
            ),
            (
                "junction_penalty",
                self.scoring.junction_penalty,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "route_shape_weight",
                self.scoring.route_shape_weight,
                true,
                "must be >= 0 (0 = off)",
            ),
            (
                "min_step_m",
                self.scoring.min_step_m,
                true,
                "must be >= 0 (0 = every fix)",
            ),
        ];
        let w = self.scoring.route_time_weight;
        if !(0.0..=1.0).contains(&w) {
            return bad("route_time_weight", w, "must be between 0 and 1");
        }
        for (name, v, zero_ok, rule) in distances {
            if !(v.is_finite() && (v > 0.0 || (zero_ok && v == 0.0))) {
                return bad(name, v, rule);
            }
        }
        Ok(())
    }
}

/// Check the columns of a batch: `x`, `y` (and `t`) of one length, and `offsets` rising from 0
/// to that length (one entry per trajectory + 1). [`Matcher::match_batch`] runs it; a caller
/// that feeds a batch in chunks runs it once first, so a bad batch fails before any work.
pub fn check_batch(x: &[f64], y: &[f64], t: Option<&[f64]>, offsets: &[usize]) -> Result<()> {
    let n = x.len();
    if y.len() != n || t.is_some_and(|t| t.len() != n) {
        return Err(Error::new(
            ErrorKind::InvalidInput,
            format!(
                "x, y and t must have the same length (got {}, {}, {})",
                n,
                y.len(),
                t.map_or(n, |t| t.len())
            ),
        ));
    }
    if offsets.first().is_some_and(|&o| o != 0)
        || offsets.last().is_some_and(|&o| o != n)
        || offsets.windows(2).any(|w| w[0] > w[1])
    {
        return Err(Error::new(
            ErrorKind::InvalidInput,
            "trajectory offsets must rise from 0 to the number of points (one entry per \
             trajectory + 1)",
        ));
    }
    Ok(())
}

/// What happened to one input point.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointStatus {
    /// The point is part of a matched piece.
    Matched = 0,
    /// No segment within the radius_m.
    NoCandidate = 1,
    /// A coordinate is NaN or infinite.
    BadCoordinate = 2,
    /// The timestamp is NaN or earlier than the previous point's.
    BadTime = 3,
    /// The timestamp equals the previous point's.
    DuplicateTime = 4,
    /// Closer than [`Scoring::min_step_m`] to the previous kept point.
    Thinned = 5,
}

/// Why a matched piece ended.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PieceEnd {
    /// The trajectory ended.
    End = 0,
    /// No candidate of the next kept point is reachable within the bound(s).
    Unreachable = 1,
    /// Reachable, but only faster than `max_speed_mps`.
    TooFast = 2,
}

/// A connected matched piece of one trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Piece {
    /// Index (in the trajectory) of each matched point.
    pub points: Vec<u32>,
    /// Matched segment of each point.
    pub opath: Vec<u32>,
    /// Position of each point's projection along its segment.
    pub offset: Vec<f64>,
    /// Distance from each point to its segment.
    pub dist: Vec<f64>,
    /// Emission probability of each matched candidate.
    pub ep: Vec<f64>,
    /// Transition probability into each point (NaN for the first point).
    pub tp: Vec<f64>,
    /// The connected segment sequence driven.
    pub cpath: Vec<u32>,
    /// Index in `cpath` of each point's segment.
    pub cpath_index: Vec<u32>,
    /// Why the piece ended.
    pub end: PieceEnd,
}

/// The result for one trajectory.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MatchResult {
    /// The matched pieces in trajectory order.
    pub pieces: Vec<Piece>,
    /// One status per input point.
    pub status: Vec<PointStatus>,
}

/// One trajectory: coordinates in the network's metric CRS, optional timestamps (seconds).
#[derive(Debug, Clone, Copy)]
pub struct Trajectory<'a> {
    pub x: &'a [f64],
    pub y: &'a [f64],
    pub t: Option<&'a [f64]>,
}

/// One candidate of one fix in the Viterbi lattice (shared with [`crate::online`]).
#[derive(Clone, Copy)]
pub(crate) struct State {
    pub(crate) c: Candidate,
    pub(crate) log_ep: f64,
    /// Per-candidate terms beyond FMM (heading, road-class prior); 0 in FMM-exact mode.
    pub(crate) prior: f64,
    /// The transition into this state was scored on a min-cost route (not the UBODT's).
    pub(crate) via_cost: bool,
    pub(crate) score: f64,
    /// The predecessor: an index into the caller's state storage (`NO_PREV` when none).
    pub(crate) prev: u32,
    pub(crate) tp: f64,
}

/// What the transition model needs to know of two consecutive kept fixes.
#[derive(Clone, Copy)]
pub(crate) struct Gap {
    /// Straight-line distance between them.
    eu: f64,
    /// Seconds between them (0 when untimed).
    dt: f64,
    /// The longest route the speed bound allows (infinite when off or untimed).
    max_sp: f64,
}

/// A trajectory's own rows by source node (FxHash: node ids, looked up once per candidate and
/// step, where SipHash's cost showed in profiles).
type RowMap<R> = HashMap<u32, Arc<R>, rustc_hash::FxBuildHasher>;

/// Per-thread scratch space, reused across trajectories.
#[derive(Default)]
pub struct Workspace {
    pub(crate) states: Vec<State>,
    layer_off: Vec<usize>,
    kept: Vec<u32>,
    /// Posterior decoding: the log transition of every candidate pair into each layer (the
    /// step's `pairs`, row-major), from `pairs_off[j]` for layer `j` (empty for a piece's first).
    pairs: Vec<f64>,
    pairs_off: Vec<usize>,
    pub(crate) step: StepScratch,
}

/// The scratch space and caches of one Viterbi step (batch and online).
#[derive(Default)]
pub(crate) struct StepScratch {
    best: Vec<(f64, u32, f64)>,
    lane_t: Vec<u32>,
    lane_q: Vec<u32>,
    lane_sel: Vec<u32>,
    lane_i: Vec<u32>,
    dijkstra: Option<Dijkstra>,
    /// Fallback rows of this trajectory by source node (shared with the job's cache, if any).
    fallback: RowMap<Settled>,
    cost_dijkstra: Option<CostDijkstra>,
    /// Min-cost rows of this trajectory by source node (shared with the job's cache, if any).
    cost_rows: RowMap<CostRows>,
    /// Turn-priced rows of this trajectory by source segment ([`Scoring::turn_cost_m`]).
    turn_rows: HashMap<u32, TurnRows>,
    /// Rows dropped from `turn_rows`, whose buffers the next searches reuse.
    turn_spare: Vec<TurnRows>,
    /// The targets of one source's turn-priced search (those it could still win).
    turn_live: Vec<u32>,
    /// The step's network lower bound for the turn-priced searches.
    turn_net: NetBound,
    /// Tests: search every source toward all targets of the layer to the step's bound, by the
    /// straight-line lower bound (as before `turn_live` and `turn_net`).
    #[cfg(test)]
    turn_all_targets: bool,
    /// When set, a step scores every candidate pair (no pruning) and leaves the log transition
    /// of pair `(a, b)` in `pairs[a * n_b + b]` (`-inf` where there is none), for posterior
    /// decoding ([`Scoring::posterior_temperature`]).
    record: bool,
    pairs: Vec<f64>,
}

impl StepScratch {
    #[cfg(test)]
    pub(crate) fn cost_rows_mut(&mut self) -> &mut RowMap<CostRows> {
        &mut self.cost_rows
    }

    /// Forget the cached fallback and min-cost searches when more than `max` sources are
    /// cached (a long-lived online session would otherwise keep every one). A dropped row is
    /// searched again when needed, with the same result.
    pub(crate) fn trim(&mut self, max: usize) {
        if self.fallback.len() > max {
            self.fallback.clear();
        }
        if self.cost_rows.len() > max {
            self.cost_rows.clear();
        }
        if self.turn_rows.len() > max {
            self.clear_turn_rows();
        }
    }

    /// Forget the turn-priced rows, keeping (some of) their buffers for the next searches.
    pub(crate) fn clear_turn_rows(&mut self) {
        let keep = TURN_SPARE_MAX.saturating_sub(self.turn_spare.len());
        self.turn_spare
            .extend(self.turn_rows.drain().map(|(_, r)| r).take(keep));
        self.turn_rows.clear();
    }
}

/// What [`turn_route::TurnSearch::prepare_bound`] is asked for one step: made before the
/// step's first turn-priced search, if it needs one, and named by `id` (0: not made yet).
#[derive(Default)]
pub(crate) struct NetBound {
    sources: Vec<u32>,
    targets: Vec<u32>,
    bound: f64,
    id: u64,
}

/// At most this many spare turn-priced rows per workspace ([`StepScratch::clear_turn_rows`]):
/// enough for the searches of a long trajectory, a few MB.
const TURN_SPARE_MAX: usize = 1024;

/// The matcher: a graph, its spatial index, a UBODT and a validated config.
pub struct Matcher<'a> {
    g: &'a Graph,
    index: &'a SegmentIndex,
    routes: Routes<'a>,
    cfg: MatchConfig,
    road_speed_mps: Option<&'a [f64]>,
    /// Cost per metre of each segment when `route_time_weight > 0` and speeds are known.
    cost_per_m: Option<Cow<'a, [f64]>>,
    /// The least of `cost_per_m` (1 without), for the turn-priced search's lower bound.
    least_cost_per_m: OnceLock<f64>,
    /// Min-cost rows shared across the trajectories of a job ([`Matcher::with_route_cache`]).
    cost_cache: Option<CostCache>,
    /// When a min-cost search stops ([`Matcher::with_route_cache`]).
    cost_stop: Stop,
    cost_stats: CostStats,
    /// The fastest road speed (m/s) when speeds are known.
    v_max: f64,
}

pub(crate) const NO_PREV: u32 = u32::MAX;
pub(crate) const NO_ROW: u32 = u32::MAX;
const NO_EDGE: u32 = u32::MAX;
/// Beyond FMM, a route between two fixes may cost at most this many times the straight line
/// between them plus twice the GPS error (metres, or cost units of the min-cost search:
/// metres at the fastest road speed); it bounds the min-cost search and the fallback.
const DETOUR_FACTOR: f64 = 3.0;

/// `ln(sum_i exp(f(i)))` over `i < n`, without overflow (`-inf` when every term is).
fn log_sum_exp(n: usize, f: impl Fn(usize) -> f64) -> f64 {
    let m = (0..n).map(&f).fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + (0..n).map(|i| (f(i) - m).exp()).sum::<f64>().ln()
}

/// Find each of `targets` in the sorted `row`: `out[l]` is its position, or `NO_ROW`.
/// All lanes step through the same halving sequence with branch-free updates, so the loads
/// of different lanes are independent and the CPU overlaps their cache misses.
pub(crate) fn batch_search(row: &[u32], targets: &[u32], out: &mut Vec<u32>) {
    out.clear();
    if row.is_empty() {
        out.resize(targets.len(), NO_ROW);
        return;
    }
    out.resize(targets.len(), 0);
    let mut len = row.len();
    while len > 1 {
        let half = len / 2;
        for (o, &t) in out.iter_mut().zip(targets) {
            let probe = *o as usize + half;
            *o = if row[probe] <= t { probe as u32 } else { *o };
        }
        len -= half;
    }
    for (o, &t) in out.iter_mut().zip(targets) {
        if row[*o as usize] != t {
            *o = NO_ROW;
        }
    }
}

impl<'a> Matcher<'a> {
    pub fn new(
        g: &'a Graph,
        index: &'a SegmentIndex,
        routes: impl Into<Routes<'a>>,
        cfg: MatchConfig,
    ) -> Result<Self> {
        cfg.validate()?;
        let routes = routes.into();
        if !routes.fits(g) {
            return Err(Error::new(
                ErrorKind::Mismatch,
                format!(
                    "the UBODT has {} nodes, the network {}: it belongs to another network",
                    routes.n_nodes(),
                    g.n_nodes()
                ),
            ));
        }
        Ok(Self {
            g,
            index,
            routes,
            cfg,
            road_speed_mps: None,
            cost_per_m: None,
            least_cost_per_m: OnceLock::new(),
            cost_cache: None,
            cost_stop: Stop::Bound,
            cost_stats: CostStats::default(),
            v_max: 0.0,
        })
    }

    /// Give the road speed of every segment (m/s, e.g. from maxspeed or road class), used by
    /// [`Scoring::speed_weight`]; without it that term is off.
    pub fn with_road_speeds(mut self, road_speed_mps: &'a [f64]) -> Result<Self> {
        if road_speed_mps.len() != self.g.n_segments() {
            return Err(Error::new(
                ErrorKind::InvalidInput,
                format!(
                    "road_speed_mps has {} entries, the network {} segments",
                    road_speed_mps.len(),
                    self.g.n_segments()
                ),
            ));
        }
        if let Some(i) = road_speed_mps
            .iter()
            .position(|&v| !(v.is_finite() && v > 0.0))
        {
            return Err(Error::new(
                ErrorKind::InvalidValue,
                format!(
                    "road_speed_mps[{i}] = {} is invalid: must be a positive speed",
                    road_speed_mps[i]
                ),
            ));
        }
        self.road_speed_mps = Some(road_speed_mps);
        let v_max = road_speed_mps.iter().fold(0.0f64, |m, &v| m.max(v));
        self.v_max = v_max;
        let w = self.cfg.scoring.route_time_weight;
        if w > 0.0 {
            self.cost_per_m = Some(Cow::Owned(
                road_speed_mps
                    .iter()
                    .map(|&v| (1.0 - w) + w * v_max / v)
                    .collect(),
            ));
            self.least_cost_per_m = OnceLock::new();
        }
        Ok(self)
    }

    /// The per-metre route costs [`Self::with_road_speeds`] derived (with `route_time_weight`).
    pub fn route_costs(&self) -> Option<&[f64]> {
        self.cost_per_m.as_deref()
    }

    /// [`Self::with_road_speeds`] for speeds it has already checked and the costs it derived
    /// ([`Self::route_costs`]) under the same config: O(1), for a matcher rebuilt per call
    /// (an online session's).
    pub fn with_checked_speeds(
        mut self,
        road_speed_mps: &'a [f64],
        costs: Option<&'a [f64]>,
    ) -> Self {
        debug_assert_eq!(road_speed_mps.len(), self.g.n_segments());
        self.road_speed_mps = Some(road_speed_mps);
        self.cost_per_m = costs.map(Cow::Borrowed);
        self.least_cost_per_m = OnceLock::new();
        self
    }

    /// Share the min-cost rows of [`Scoring::route_time_weight`] across the trajectories of
    /// every batch this matcher runs, in at most `max_bytes` ([`CostCache`]; 0 = each
    /// trajectory its own), and stop each search as `stop` says (by default at the bound).
    /// The result is the same whatever the two.
    pub fn with_route_cache(mut self, max_bytes: usize, stop: Stop) -> Self {
        self.cost_cache = (max_bytes > 0).then(|| CostCache::new(max_bytes));
        self.cost_stop = stop;
        self
    }

    /// Counters of the min-cost searches so far: `(lookups, cache hits, searches, settled
    /// nodes, cache evictions, fallback lookups, fallback cache hits, turn-priced lookups,
    /// turn-priced searches, segments they settled, network bounds made for them, segments
    /// those settled)` ([`CostStats`]).
    pub fn route_stats(&self) -> [u64; 12] {
        self.cost_stats.snapshot()
    }

    /// The min-cost row of `source` answering costs up to `bound` for `targets` (sorted,
    /// distinct; [`CostRows::answers`]): the trajectory's own, else the job's cache, else a
    /// search (callers ignore entries beyond `bound`). `found[i]` is then the position of
    /// `targets[i]` in the row, or `NO_ROW` ([`CostRows::locate`]).
    #[allow(clippy::too_many_arguments)]
    fn cost_row<'w>(
        &self,
        source: u32,
        bound: f64,
        targets: &[u32],
        found: &mut Vec<u32>,
        cost_per_m: &[f64],
        dj: &mut Option<CostDijkstra>,
        rows: &'w mut RowMap<CostRows>,
    ) -> &'w CostRows {
        let g = self.g;
        let st = &self.cost_stats;
        let own = rows.get(&source);
        if !own.is_some_and(|r| r.locate(source, bound, targets, found)) {
            st.lookups.fetch_add(1, Relaxed);
            let mut at_least = own.map_or(0.0, |r| r.bound);
            let cached = match &self.cost_cache {
                Some(c) => c.get(source, bound, targets, found),
                None => Err(0.0),
            };
            let row = match cached {
                Ok(r) => {
                    st.hits.fetch_add(1, Relaxed);
                    r
                }
                Err(went) => {
                    at_least = at_least.max(went);
                    let stop = match self.cost_stop {
                        Stop::Bound => Stop::Bound,
                        Stop::Targets { slack, .. } => Stop::Targets { at_least, slack },
                    };
                    let dj = dj.get_or_insert_with(|| CostDijkstra::new(g.n_nodes()));
                    let mut out = Vec::new();
                    let complete =
                        dj.run_until(g, cost_per_m, source, bound, targets, stop, &mut out);
                    st.searches.fetch_add(1, Relaxed);
                    st.settled.fetch_add(out.len() as u64 + 1, Relaxed);
                    let r = Arc::new(CostRows::new(complete, &out));
                    batch_search(&r.node, targets, found);
                    if let Some(c) = &self.cost_cache {
                        c.insert(source, r.clone(), st);
                    }
                    r
                }
            };
            rows.insert(source, row);
        }
        &rows[&source]
    }

    /// Viterbi step into layer `j` over min-cost routes ([`Scoring::route_time_weight`]).
    /// Returns `(connected, reachable)`; the states of layer `j` are set when connected.
    fn cost_pass(
        &self,
        cost_per_m: &[f64],
        a_states: &[State],
        a_base: u32,
        b_states: &mut [State],
        gap: Gap,
        sc: &mut StepScratch,
    ) -> (bool, bool) {
        let (us, vs) = (self.g.u(), self.g.v());
        let bound = self.cost_bound(gap.eu);
        let StepScratch {
            best,
            cost_dijkstra,
            cost_rows,
            lane_t: targets,
            lane_q: target_of,
            lane_i: found,
            record,
            pairs,
            ..
        } = sc;
        let nb = b_states.len();
        // The start nodes of the layer's candidates: a search may stop once all are settled.
        targets.clear();
        targets.extend(b_states.iter().map(|s| us[s.c.edge as usize]));
        targets.sort_unstable();
        targets.dedup();
        // Each candidate's start node as an index into `targets`; the nodes are then looked
        // up in each row once and together (`batch_search`), not once per candidate pair.
        target_of.clear();
        target_of.extend(b_states.iter().map(|s| {
            let t = us[s.c.edge as usize];
            targets.partition_point(|&x| x < t) as u32
        }));
        best.clear();
        best.resize(b_states.len(), (f64::NEG_INFINITY, NO_PREV, f64::NAN));
        let w = |e: u32| cost_per_m[e as usize];
        let mut reachable = false;
        // The segments of a route between two candidates ([`Self::route_penalty`]).
        let path_buf = std::cell::RefCell::new(Vec::new());
        for (a, sa) in a_states.iter().enumerate() {
            if sa.score == f64::NEG_INFINITY {
                continue;
            }
            let src = vs[sa.c.edge as usize];
            let row = self.cost_row(
                src,
                bound,
                &targets[..],
                found,
                cost_per_m,
                cost_dijkstra,
                cost_rows,
            );
            let route = |b: usize, sb: &State| {
                if us[sb.c.edge as usize] == src {
                    let pen = self.route_penalty(&sa.c, &sb.c, &[], gap.eu);
                    return Some((0.0, 0.0, NO_EDGE, pen));
                }
                match found[target_of[b] as usize] {
                    NO_ROW => None,
                    i if row.cost[i as usize] <= bound => {
                        let i = i as usize;
                        let pen = if self.route_terms() {
                            let mut via = path_buf.borrow_mut();
                            self.cost_row_path(row, src, i, &mut via);
                            self.route_penalty(&sa.c, &sb.c, &via, gap.eu)
                        } else {
                            0.0
                        };
                        Some((row.cost[i], row.dist[i], row.last[i], pen))
                    }
                    _ => None,
                }
            };
            let rec = record.then(|| &mut pairs[a * nb..(a + 1) * nb]);
            reachable |= self.relax_from(a_base + a as u32, sa, b_states, gap, best, rec, w, route);
        }
        (Self::commit(b_states, best), reachable)
    }

    /// The pair loop shared by the min-cost passes: scores every move from `sa` (state index
    /// `a_at`) into the candidates `b_states`, keeping the best per target in `best`. `w` is the
    /// cost per metre of a segment; `route(b, sb)` gives the network part of a move that leaves
    /// `sa`'s segment, `(cost, metres, last segment before b's)` from the end of `sa`'s segment to
    /// the start of `sb`'s, and the route's own log penalty ([`Self::route_penalty`]; 0 when
    /// off), or `None` when out of reach. With `rec` (posterior decoding) every
    /// move is scored and its log transition written to `rec[b]`. Returns whether any move was
    /// in reach.
    #[allow(clippy::too_many_arguments)]
    fn relax_from(
        &self,
        a_at: u32,
        sa: &State,
        b_states: &[State],
        gap: Gap,
        best: &mut [(f64, u32, f64)],
        mut rec: Option<&mut [f64]>,
        w: impl Fn(u32) -> f64,
        route: impl Fn(usize, &State) -> Option<(f64, f64, u32, f64)>,
    ) -> bool {
        let Gap { eu, dt, max_sp } = gap;
        let ea = sa.c.edge;
        let rest = self.g.length_m()[ea as usize] - sa.c.offset;
        let mut reachable = false;
        for (b, sb) in b_states.iter().enumerate() {
            if rec.is_none() && sa.score + sb.log_ep + sb.prior < best[b].0 {
                continue; // tp <= 1: `a` cannot win for `b`
            }
            let cb = sb.c;
            let stays = self.stays(&sa.c, &cb);
            let (cost, dist, last, pen) = if stays {
                let d = (cb.offset - sa.c.offset).max(0.0);
                (d * w(ea), d, NO_EDGE, 0.0)
            } else {
                let Some((c, d, last, n)) = route(b, sb) else {
                    continue;
                };
                (
                    c + rest * w(ea) + cb.offset * w(cb.edge),
                    d + rest + cb.offset,
                    last,
                    n,
                )
            };
            reachable = true;
            if dist > max_sp {
                continue;
            }
            let l = self.transition_log(&sa.c, &cb, cost, dist, eu, dt, stays, last) - pen;
            if let Some(r) = rec.as_deref_mut() {
                r[b] = l;
            }
            let score = sa.score + l + sb.log_ep + sb.prior;
            let bb = &mut best[b];
            // Equal scores: the later state wins, whatever order the sources come in.
            if (score > bb.0 || (score == bb.0 && a_at > bb.1)) && score > f64::NEG_INFINITY {
                *bb = (score, a_at, l.exp());
            }
        }
        reachable
    }

    /// Writes the best moves of a min-cost pass into its layer when any candidate was reached;
    /// returns whether one was (the layer is connected).
    fn commit(b_states: &mut [State], best: &[(f64, u32, f64)]) -> bool {
        let connected = best.iter().any(|bb| bb.1 != NO_PREV);
        if connected {
            for (st, bb) in b_states.iter_mut().zip(best.iter()) {
                st.score = bb.0;
                st.prev = bb.1;
                st.tp = bb.2;
                st.via_cost = true;
            }
        }
        connected
    }

    /// The turn-priced row of segment `source` answering costs up to `bound` for `targets`:
    /// the trajectory's own, else a search stopping at them ([`crate::turn_route::search`]).
    /// `net`: the step's network lower bound, made here before the step's first search
    /// ([`turn_route::TurnSearch::prepare_bound`]).
    fn turn_row<'w>(
        &self,
        source: u32,
        bound: f64,
        targets: &[u32],
        mut net: Option<&mut NetBound>,
        rows: &'w mut HashMap<u32, TurnRows>,
        spare: &mut Vec<TurnRows>,
    ) -> &'w TurnRows {
        let st = &self.cost_stats;
        st.turn_lookups.fetch_add(1, Relaxed);
        if !rows.get(&source).is_some_and(|r| r.answers(bound, targets)) {
            let c = self.cost_per_m.as_deref();
            let tc = self.cfg.scoring.turn_cost_m;
            let w = *self
                .least_cost_per_m
                .get_or_init(|| turn_route::least_cost_per_m(c));
            let g = self.g;
            let mut r = rows
                .remove(&source)
                .or_else(|| spare.pop())
                .unwrap_or_default();
            let cx = turn_route::SearchCtx::new(g, c, w, tc);
            turn_route::with_search(g.n_segments(), |s| {
                // made for this step, unless already (by this thread's state: `id`)
                if let Some(nb) = net
                    .as_deref_mut()
                    .filter(|nb| nb.id == 0 || nb.id != s.bound_id())
                {
                    let n = s.prepare_bound(&cx, &nb.sources, &nb.targets, nb.bound);
                    nb.id = s.bound_id();
                    st.turn_bounds.fetch_add(1, Relaxed);
                    st.turn_bound_settled.fetch_add(n as u64, Relaxed);
                }
                s.run_into(
                    &cx,
                    source,
                    bound,
                    targets,
                    net.map(|nb| nb.id),
                    &mut r,
                    |_, _, _| false,
                )
            });
            st.turn_searches.fetch_add(1, Relaxed);
            st.turn_settled.fetch_add(r.rows.len() as u64, Relaxed);
            rows.insert(source, r);
        }
        &rows[&source]
    }

    /// Viterbi step into layer `j` over turn-priced routes ([`Scoring::turn_cost_m`]), as
    /// [`Self::cost_pass`]. Returns `(connected, reachable)`.
    fn turn_pass(
        &self,
        a_states: &[State],
        a_base: u32,
        b_states: &mut [State],
        gap: Gap,
        sc: &mut StepScratch,
    ) -> (bool, bool) {
        let bound = self.cost_bound(gap.eu);
        let w = |e: u32| self.cost_per_m.as_deref().map_or(1.0, |c| c[e as usize]);
        #[cfg(test)]
        let all_targets = sc.turn_all_targets;
        #[cfg(not(test))]
        let all_targets = false;
        let StepScratch {
            best,
            turn_rows,
            turn_spare,
            turn_live: live,
            turn_net: net,
            lane_q: order,
            record,
            pairs,
            ..
        } = sc;
        let nb = b_states.len();
        best.clear();
        best.resize(b_states.len(), (f64::NEG_INFINITY, NO_PREV, f64::NAN));
        // Best-scored sources first: a target that a source cannot win against the moves
        // already scored (a transition's log-probability is at most 0, the test of
        // `relax_from`) is not searched for, and a source that can win none needs no search.
        // `relax_from` breaks ties by state index, so the order does not change the result;
        // and a source is skipped only when every target already has a move, i.e. when the
        // layer is connected and `reachable` is not used. When recording every pair
        // (`record`), every target is searched for.
        order.clear();
        order.extend(
            (0..a_states.len() as u32).filter(|&a| a_states[a as usize].score != f64::NEG_INFINITY),
        );
        order.sort_unstable_by(|&x, &y| {
            let (sx, sy) = (a_states[x as usize].score, a_states[y as usize].score);
            sy.total_cmp(&sx).then(x.cmp(&y))
        });
        // The network lower bound of this step's searches (made before the first search, if
        // any): from every source searched to every target.
        net.id = 0;
        net.bound = bound;
        net.sources.clear();
        net.sources
            .extend(order.iter().map(|&a| a_states[a as usize].c.edge));
        net.targets.clear();
        net.targets.extend(b_states.iter().map(|s| s.c.edge));
        net.targets.sort_unstable();
        net.targets.dedup();
        let use_net = !all_targets;
        let mut reachable = false;
        // The segments of a route between two candidates ([`Self::route_penalty`]).
        let path_buf = std::cell::RefCell::new(Vec::new());
        for &a in order.iter() {
            let sa = &a_states[a as usize];
            // The targets `relax_from` will ask a route for: those `sa` may still win (all when
            // recording), less those it reaches along its own segment (`stays`: no route).
            live.clear();
            let mut can_win = false;
            for (sb, bb) in b_states.iter().zip(best.iter()) {
                // The negation of `relax_from`'s test, NaN included.
                let beaten = sa.score + sb.log_ep + sb.prior < bb.0;
                if *record || !beaten {
                    can_win = true;
                    if !self.stays(&sa.c, &sb.c) {
                        live.push(sb.c.edge);
                    }
                }
            }
            if all_targets {
                live.clear();
                live.extend(b_states.iter().map(|s| s.c.edge));
            }
            if !can_win {
                continue;
            }
            let row = (!live.is_empty()).then(|| {
                let nb = use_net.then_some(&mut *net);
                self.turn_row(sa.c.edge, bound, live, nb, turn_rows, turn_spare)
            });
            let route = |_: usize, sb: &State| match row.and_then(|r| r.get(sb.c.edge)) {
                Some(&(_, c, d, prev)) if c <= bound => {
                    let pen = match row {
                        Some(r) if self.route_terms() => {
                            let mut via = path_buf.borrow_mut();
                            via.clear();
                            r.path(sa.c.edge, sb.c.edge, &mut via);
                            self.route_penalty(&sa.c, &sb.c, &via, gap.eu)
                        }
                        _ => 0.0,
                    };
                    Some((c, d, prev, pen))
                }
                _ => None,
            };
            let a_i = a as usize;
            let rec = record.then(|| &mut pairs[a_i * nb..(a_i + 1) * nb]);
            reachable |= self.relax_from(a_base + a, sa, b_states, gap, best, rec, w, route);
        }
        (Self::commit(b_states, best), reachable)
    }

    /// Append the turn-priced route from `a` to `b` (excluding `a`, including `b`): the row the
    /// transition was scored on, or the same search again with the largest bound.
    fn connect_turn(
        &self,
        a: &Candidate,
        b: &Candidate,
        ws: &mut StepScratch,
        out: &mut Vec<u32>,
    ) -> bool {
        let cap = self.cost_cap();
        let (ea, eb) = (a.edge, b.edge);
        let row = self.turn_row(ea, cap, &[eb], None, &mut ws.turn_rows, &mut ws.turn_spare);
        if row.path(ea, eb, out) {
            out.push(eb);
            return true;
        }
        false
    }

    /// The bound of the min-cost search between fixes `eu` apart: a true route between two
    /// fixes is rarely longer than a few straight lines between them (plus the GPS error at
    /// both ends); bounding the search there keeps it local.
    fn cost_bound(&self, eu: f64) -> f64 {
        (DETOUR_FACTOR * (eu + 2.0 * self.cfg.gps_error_m)).min(self.cost_cap())
    }

    /// The largest bound of a min-cost search (a row run with it serves any gap).
    fn cost_cap(&self) -> f64 {
        self.routes.delta_m().max(self.cfg.fallback_delta_m)
    }

    fn is_reverse(&self, a: u32, b: u32) -> bool {
        let (u, v) = (self.g.u(), self.g.v());
        u[a as usize] == v[b as usize] && v[a as usize] == u[b as usize]
    }

    /// 1 when the end of segment `e` is a junction of [`Scoring::junction_penalty`] (at least
    /// two successors other than its U-turn), else 0; always 0 when the term is off.
    fn junctions(&self, e: u32) -> u32 {
        if self.cfg.scoring.junction_penalty <= 0.0 {
            return 0;
        }
        let ways = self.g.successors(e).iter();
        u32::from(ways.filter(|&&f| !self.is_reverse(e, f)).nth(1).is_some())
    }

    /// Whether a route's own terms are on ([`Self::route_penalty`]).
    fn route_terms(&self) -> bool {
        let sc = &self.cfg.scoring;
        sc.junction_penalty > 0.0 || sc.route_shape_weight > 0.0
    }

    /// The segments of the min-cost route of `row` (searched from node `src`) into its `i`-th
    /// node, last first, into `out` (cleared first).
    fn cost_row_path(&self, row: &CostRows, src: u32, i: usize, out: &mut Vec<u32>) {
        let us = self.g.u();
        out.clear();
        let mut at = Some(i);
        for _ in 0..=row.node.len() {
            let Some(i) = at else { break };
            if row.node[i] == src {
                break;
            }
            let e = row.last[i];
            out.push(e);
            at = row.find(us[e as usize]);
        }
    }

    /// The log penalty of a route's own terms, from candidate `a` through the segments `via`
    /// (in any order) to candidate `b`, between fixes `eu` apart: [`Scoring::junction_penalty`]
    /// per junction passed and [`Scoring::route_shape_weight`] x the farthest the route strays
    /// from the straight line between the candidates, per metre between the fixes.
    fn route_penalty(&self, a: &Candidate, b: &Candidate, via: &[u32], eu: f64) -> f64 {
        let sc = &self.cfg.scoring;
        let mut pen = 0.0;
        if sc.junction_penalty > 0.0 {
            let n = self.junctions(a.edge) + via.iter().map(|&e| self.junctions(e)).sum::<u32>();
            pen += sc.junction_penalty * f64::from(n);
        }
        if sc.route_shape_weight > 0.0 && eu > 0.0 {
            let (p, q) = (a.point, b.point);
            let d = [q[0] - p[0], q[1] - p[1]];
            let l2 = d[0] * d[0] + d[1] * d[1];
            let off_line = |z: &[f64; 2]| {
                let t = if l2 > 0.0 {
                    (((z[0] - p[0]) * d[0] + (z[1] - p[1]) * d[1]) / l2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                (z[0] - p[0] - t * d[0]).hypot(z[1] - p[1] - t * d[1])
            };
            let end_of_a = self.g.geometry(a.edge).last().map_or(0.0, off_line);
            let lateral = via
                .iter()
                .flat_map(|&e| self.g.geometry(e))
                .map(off_line)
                .fold(end_of_a, f64::max);
            pen += sc.route_shape_weight * lateral / eu;
        }
        pen
    }

    /// Unit direction of segment `e` at `offset` (along its polyline).
    fn direction_at(&self, e: u32, offset: f64) -> [f64; 2] {
        let pts = self.g.geometry(e);
        let len = self.g.length_m()[e as usize];
        let planar = self.index.planar_length(e);
        let mut left = if len > 0.0 {
            offset / len * planar
        } else {
            0.0
        };
        let mut dir = [0.0, 0.0];
        for w in pts.windows(2) {
            let d = [w[1][0] - w[0][0], w[1][1] - w[0][1]];
            let l = d[0].hypot(d[1]);
            if l > 0.0 {
                dir = [d[0] / l, d[1] / l];
            }
            left -= l;
            if left <= 0.0 && l > 0.0 {
                break;
            }
        }
        dir
    }

    /// The heading term of every candidate: its segment's direction against the displacement
    /// into its fix from the previous kept fix (for the first fix: out of it to the next).
    fn heading_priors(&self, traj: Trajectory<'_>, ws: &mut Workspace) {
        let w = self.cfg.scoring.heading_weight;
        let n_layers = ws.kept.len();
        if w <= 0.0 || n_layers < 2 {
            return;
        }
        for j in 0..n_layers {
            let (ia, ib) = if j == 0 {
                (ws.kept[0] as usize, ws.kept[1] as usize)
            } else {
                (ws.kept[j - 1] as usize, ws.kept[j] as usize)
            };
            let d = [traj.x[ib] - traj.x[ia], traj.y[ib] - traj.y[ia]];
            for s in ws.layer_off[j]..ws.layer_off[j + 1] {
                ws.states[s].prior += self.heading_prior(&ws.states[s].c, d);
            }
        }
    }

    /// The road-class prior of candidate `c` ([`Scoring::class_prior_weight`]; 0 when off or
    /// without road speeds).
    fn class_prior(&self, c: &Candidate) -> f64 {
        let w = self.cfg.scoring.class_prior_weight;
        match (self.road_speed_mps, w > 0.0) {
            (Some(v), true) => w * (v[c.edge as usize] / self.v_max).ln(),
            _ => 0.0,
        }
    }

    /// The heading term of candidate `c` for the displacement `d` between two consecutive
    /// kept fixes (0 when the term is off, the displacement within the GPS error or beyond
    /// [`Scoring::heading_max_gap_m`]).
    pub(crate) fn heading_prior(&self, c: &Candidate, d: [f64; 2]) -> f64 {
        let w = self.cfg.scoring.heading_weight;
        let max_gap = self.cfg.scoring.heading_max_gap_m;
        let l = d[0].hypot(d[1]);
        if w <= 0.0 || l <= self.cfg.gps_error_m || (max_gap > 0.0 && l > max_gap) {
            return 0.0;
        }
        let dir = self.direction_at(c.edge, c.offset);
        let cos = (d[0] * dir[0] + d[1] * dir[1]) / l;
        w * (cos - 1.0)
    }

    /// Whether the fix at `p` is thinned away: closer than [`Scoring::min_step_m`] to the
    /// previous kept fix `prev` (the batch and the online matcher alike).
    pub(crate) fn thinned(&self, prev: Option<[f64; 2]>, p: [f64; 2]) -> bool {
        let min = self.cfg.scoring.min_step_m;
        min > 0.0 && prev.is_some_and(|q| (p[0] - q[0]).hypot(p[1] - q[1]) < min)
    }

    /// The candidates of a fix at `p`, `prev` the previous kept fix (none for the first):
    /// `k` within `radius_m`, or more and wider beyond [`Scoring::sparse_gap_m`]; with
    /// [`Scoring::k_roads`] `k` roads, a two-way street's two directions taking one slot.
    pub(crate) fn candidates(&self, prev: Option<[f64; 2]>, p: [f64; 2]) -> Vec<Candidate> {
        let (cfg, sc) = (&self.cfg, &self.cfg.scoring);
        let sparse = (sc.sparse_k > cfg.k || sc.sparse_radius_m > cfg.radius_m)
            && prev.is_some_and(|q| (p[0] - q[0]).hypot(p[1] - q[1]) >= sc.sparse_gap_m);
        let (k, r) = if sparse {
            (cfg.k.max(sc.sparse_k), cfg.radius_m.max(sc.sparse_radius_m))
        } else {
            (cfg.k, cfg.radius_m)
        };
        if !sc.k_roads {
            return self.index.nearest(self.g, p, k, r);
        }
        // The k nearest roads have at most 2 k segments, all among the 2 k nearest segments
        // (each road's nearer direction is nearer than the k-th road; the twins share it).
        let mut out = self.index.nearest(self.g, p, 2 * k, r);
        let mut roads = 0;
        let mut keep = vec![false; out.len()];
        for i in 0..out.len() {
            let e = out[i].edge;
            if (0..i).any(|j| keep[j] && self.is_reverse(out[j].edge, e)) {
                keep[i] = true; // the twin of a road already taken: no new slot
            } else if roads < k {
                keep[i] = true;
                roads += 1;
            }
        }
        let mut it = keep.iter();
        out.retain(|_| *it.next().unwrap_or(&false));
        out
    }

    /// The lattice state of candidate `c` before any transition: its emission and road-class
    /// prior (the heading term, which needs the neighbouring fix, is added to `prior` later).
    pub(crate) fn state(&self, c: Candidate) -> State {
        State {
            c,
            log_ep: self.log_emission(c.dist),
            prior: self.class_prior(&c),
            via_cost: false,
            score: f64::NEG_INFINITY,
            prev: NO_PREV,
            tp: f64::NAN,
        }
    }

    /// Log emission of a candidate `d` metres from its fix: the Gaussian of `gps_error_m`, or
    /// beyond [`Scoring::emission_huber_m`] its tangent there (Huber's loss).
    pub(crate) fn log_emission(&self, d: f64) -> f64 {
        let s2 = self.cfg.gps_error_m * self.cfg.gps_error_m;
        let h = self.cfg.scoring.emission_huber_m;
        if h > 0.0 && d > h {
            -(h * (d - h) + 0.5 * h * h) / s2
        } else {
            // in this order, so that the default scores are the bits they were before the option
            let ln_norm = -0.5 / s2;
            ln_norm * d * d
        }
    }

    /// The [`Gap`] between kept fixes at `pa` and `pb` (times `ta`, `tb` when timed).
    pub(crate) fn gap(&self, pa: [f64; 2], pb: [f64; 2], t: Option<(f64, f64)>) -> Gap {
        let eu = ((pb[0] - pa[0]).powi(2) + (pb[1] - pa[1]).powi(2)).sqrt();
        let max_sp = match t {
            Some((ta, tb)) if self.cfg.max_speed_mps > 0.0 => self.cfg.max_speed_mps * (tb - ta),
            _ => f64::INFINITY,
        };
        Gap {
            eu,
            dt: t.map_or(0.0, |(ta, tb)| tb - ta),
            max_sp,
        }
    }

    /// Log transition probability from `a` to `b` with route cost `sp` (the network distance
    /// unless [`Scoring::route_time_weight`]) and length `dist`, euclidean
    /// distance `eu` between the fixes, `dt` seconds between them (0 when unknown) and
    /// `last_edge` the route's last segment into `b` (`NO_EDGE` when none or unknown).
    /// FMM-exact when every [`Scoring`] term is off.
    #[allow(clippy::too_many_arguments)]
    fn transition_log(
        &self,
        a: &Candidate,
        b: &Candidate,
        sp: f64,
        dist: f64,
        eu: f64,
        dt: f64,
        stays: bool,
        last_edge: u32,
    ) -> f64 {
        let sc = &self.cfg.scoring;
        let beta = sc.beta(eu, dt);
        let mut l = if beta > 0.0 {
            -(sp - eu).abs() / beta
        } else if eu >= sp {
            0.0
        } else {
            (eu / sp).ln()
        };
        if stays && a.offset > b.offset {
            // A backward step within `reverse_tolerance_m` is read as GPS jitter: the fixes
            // moved `back` metres that the vehicle did not drive, which the emission's Gaussian
            // prices at -0.5 (back / gps_error_m)^2. Without it, staying put and driving ahead
            // on the reverse segment score alike (FMM's ratio is 1 for both) on a two-way road.
            let back = (a.offset - b.offset) / self.cfg.gps_error_m;
            l -= 0.5 * back * back;
        }
        if sc.uturn_penalty > 0.0
            && !stays
            && (a.edge == b.edge
                || self.is_reverse(a.edge, b.edge)
                || (last_edge != NO_EDGE && self.is_reverse(last_edge, b.edge)))
        {
            l -= sc.uturn_penalty;
        }
        if let (true, true, Some(v)) = (sc.speed_weight > 0.0, dt > 0.0, self.road_speed_mps) {
            let v_road = v[a.edge as usize].max(v[b.edge as usize]);
            let z = dist / dt / v_road - 1.0;
            if z > 0.0 {
                l -= sc.speed_weight * z * z;
            }
        }
        l
    }

    pub fn config(&self) -> &MatchConfig {
        &self.cfg
    }

    /// Network distance from node `s` to node `t` through the UBODT, or (when `fallback`) an
    /// on-the-fly bounded Dijkstra cached per source in `ws`.
    fn node_dist(&self, s: u32, t: u32, fallback: bool, ws: &mut StepScratch) -> Option<f64> {
        if s == t {
            return Some(0.0);
        }
        if let Some(r) = self.routes.get(self.g, s, t) {
            return Some(r.dist);
        }
        if !fallback {
            return None;
        }
        let settled = self.fallback_row(s, ws);
        settled
            .binary_search_by_key(&t, |r| r.0)
            .ok()
            .map(|i| settled[i].1)
    }

    fn fallback_row<'w>(&self, s: u32, ws: &'w mut StepScratch) -> &'w Settled {
        let g = self.g;
        let bound = self.cfg.fallback_delta_m;
        let StepScratch {
            dijkstra, fallback, ..
        } = ws;
        fallback.entry(s).or_insert_with(|| {
            // The same search (source, bound) gives the same row whatever the trajectory, so
            // the job's cache shares it (`with_route_cache`).
            let st = &self.cost_stats;
            st.fallback_lookups.fetch_add(1, Relaxed);
            if let Some(r) = self.cost_cache.as_ref().and_then(|c| c.get_dist(s)) {
                st.fallback_hits.fetch_add(1, Relaxed);
                return r;
            }
            let dj = dijkstra.get_or_insert_with(|| Dijkstra::new(g.n_nodes()));
            let mut out = Settled::new();
            dj.run(g, s, bound, &mut out);
            out.sort_unstable_by_key(|r| r.0);
            out.shrink_to_fit();
            let r = Arc::new(out);
            if let Some(c) = &self.cost_cache {
                c.insert_dist(s, r.clone(), st);
            }
            r
        })
    }

    /// Shortest-path distance between two candidates (infinite when not connected).
    pub(crate) fn sp_dist(
        &self,
        a: &Candidate,
        b: &Candidate,
        fallback: bool,
        ws: &mut StepScratch,
    ) -> f64 {
        let g = self.g;
        if a.edge == b.edge {
            if a.offset <= b.offset {
                return b.offset - a.offset;
            }
            if a.offset - b.offset <= self.cfg.reverse_tolerance_m {
                return 0.0;
            }
        }
        let rest = g.length_m()[a.edge as usize] - a.offset + b.offset;
        match self.node_dist(g.v()[a.edge as usize], g.u()[b.edge as usize], fallback, ws) {
            Some(d) => d + rest,
            None => f64::INFINITY,
        }
    }

    pub(crate) fn stays(&self, a: &Candidate, b: &Candidate) -> bool {
        a.edge == b.edge
            && (a.offset <= b.offset || a.offset - b.offset <= self.cfg.reverse_tolerance_m)
    }

    /// [`Self::connect`], or along the min-cost route when the transition was scored on one.
    pub(crate) fn connect_via(
        &self,
        a: &Candidate,
        b: &Candidate,
        via_cost: bool,
        ws: &mut StepScratch,
        out: &mut Vec<u32>,
    ) -> bool {
        if via_cost && self.cfg.scoring.turn_cost_m > 0.0 {
            return self.connect_turn(a, b, ws, out);
        }
        if via_cost {
            let g = self.g;
            let (s, t) = (g.v()[a.edge as usize], g.u()[b.edge as usize]);
            return self.connect_min_cost(s, t, b.edge, ws, out);
        }
        self.connect(a, b, ws, out)
    }

    /// Append the path from the end of `a` to `b` (excluding `a`, including `b`). Returns
    /// `false`, appending nothing, when no path is known.
    pub(crate) fn connect(
        &self,
        a: &Candidate,
        b: &Candidate,
        ws: &mut StepScratch,
        out: &mut Vec<u32>,
    ) -> bool {
        let g = self.g;
        let (s, t) = (g.v()[a.edge as usize], g.u()[b.edge as usize]);
        if self.routes.path(g, s, t, out) {
            out.push(b.edge);
            return true;
        }
        if self.cfg.fallback_delta_m <= 0.0 {
            return false;
        }
        let row = self.fallback_row(s, ws);
        let start = out.len();
        let mut cur = t;
        let us = g.u();
        for _ in 0..=row.len() {
            if cur == s {
                out[start..].reverse();
                out.push(b.edge);
                return true;
            }
            match row.binary_search_by_key(&cur, |r| r.0) {
                Ok(i) => {
                    out.push(row[i].2);
                    cur = us[row[i].2 as usize];
                }
                Err(_) => break,
            }
        }
        out.truncate(start);
        false
    }

    /// Append the min-cost route from node `s` to node `t` (the row of `s`, cached or searched
    /// again with the largest bound: the same route), then `last`.
    fn connect_min_cost(
        &self,
        s: u32,
        t: u32,
        last: u32,
        ws: &mut StepScratch,
        out: &mut Vec<u32>,
    ) -> bool {
        let start = out.len();
        let Some(w) = self.cost_per_m.as_deref() else {
            return false;
        };
        // The row the transition was scored on (it holds `t`), or, where an online session
        // dropped it, the same search again.
        let cap = self.cost_cap();
        let found = &mut ws.lane_i;
        let (dj, rows) = (&mut ws.cost_dijkstra, &mut ws.cost_rows);
        let row = self.cost_row(s, cap, &[t], found, w, dj, rows);
        let us = self.g.u();
        let mut cur = t;
        for _ in 0..=row.node.len() {
            if cur == s {
                out[start..].reverse();
                out.push(last);
                return true;
            }
            match row.find(cur) {
                Some(i) => {
                    out.push(row.last[i]);
                    cur = us[row.last[i] as usize];
                }
                None => break,
            }
        }
        out.truncate(start);
        false
    }

    /// Match one trajectory. Never panics on bad input: such points are reported in `status`.
    pub fn match_one(&self, traj: Trajectory<'_>, ws: &mut Workspace) -> MatchResult {
        let n = traj.x.len().min(traj.y.len());
        let n = traj.t.map_or(n, |t| n.min(t.len()));
        let mut status = vec![PointStatus::Matched; n];
        ws.states.clear();
        ws.layer_off.clear();
        ws.kept.clear();
        ws.step.fallback.clear();
        ws.step.cost_rows.clear();
        ws.step.clear_turn_rows();
        ws.layer_off.push(0);
        let mut last_t = f64::NEG_INFINITY;
        for i in 0..n {
            let p = [traj.x[i], traj.y[i]];
            if !(p[0].is_finite() && p[1].is_finite()) {
                status[i] = PointStatus::BadCoordinate;
                continue;
            }
            if let Some(t) = traj.t {
                let ti = t[i];
                if !ti.is_finite() || ti < last_t {
                    status[i] = PointStatus::BadTime;
                    continue;
                }
                if ti == last_t {
                    status[i] = PointStatus::DuplicateTime;
                    continue;
                }
                last_t = ti;
            }
            let prev = ws
                .kept
                .last()
                .map(|&q| [traj.x[q as usize], traj.y[q as usize]]);
            if self.thinned(prev, p) {
                status[i] = PointStatus::Thinned;
                continue;
            }
            let cands = self.candidates(prev, p);
            if cands.is_empty() {
                status[i] = PointStatus::NoCandidate;
                continue;
            }
            ws.states.extend(cands.into_iter().map(|c| self.state(c)));
            ws.layer_off.push(ws.states.len());
            ws.kept.push(i as u32);
        }

        let mut pieces = Vec::new();
        let n_layers = ws.kept.len();
        if n_layers == 0 {
            return MatchResult { pieces, status };
        }
        self.heading_priors(traj, ws);
        let posterior = self.cfg.scoring.posterior_temperature > 0.0;
        ws.step.record = posterior;
        ws.pairs.clear();
        ws.pairs_off.clear();
        ws.pairs_off.push(0);
        let mut piece_start = 0usize;
        for s in ws.layer_off[0]..ws.layer_off[1] {
            ws.states[s].score = ws.states[s].log_ep + ws.states[s].prior;
        }
        for j in 1..n_layers {
            let end = self.update_layer(traj, j, ws);
            if posterior {
                ws.pairs_off.push(ws.pairs.len());
                if end.is_none() {
                    ws.pairs.extend_from_slice(&ws.step.pairs);
                }
            }
            if let Some(reason) = end {
                pieces.extend(self.backtrack(piece_start, j - 1, reason, ws));
                piece_start = j;
                for s in ws.layer_off[j]..ws.layer_off[j + 1] {
                    let st = &mut ws.states[s];
                    st.score = st.log_ep + st.prior;
                    st.prev = NO_PREV;
                    st.tp = f64::NAN;
                }
            }
        }
        pieces.extend(self.backtrack(piece_start, n_layers - 1, PieceEnd::End, ws));
        MatchResult { pieces, status }
    }

    /// Viterbi step into layer `j`. Returns why the piece must end before `j`, if it must.
    fn update_layer(&self, traj: Trajectory<'_>, j: usize, ws: &mut Workspace) -> Option<PieceEnd> {
        let (ia, ib) = (ws.kept[j - 1] as usize, ws.kept[j] as usize);
        let gap = self.gap(
            [traj.x[ia], traj.y[ia]],
            [traj.x[ib], traj.y[ib]],
            traj.t.map(|t| (t[ia], t[ib])),
        );
        let (a0, b0, b1) = (ws.layer_off[j - 1], ws.layer_off[j], ws.layer_off[j + 1]);
        let (head, tail) = ws.states.split_at_mut(b0);
        self.step(
            &head[a0..],
            a0 as u32,
            &mut tail[..b1 - b0],
            gap,
            &mut ws.step,
        )
    }

    /// One Viterbi step from the states of one kept fix into those of the next (`b`), for the
    /// batch matcher and [`crate::online`] alike: the min-cost pass when route costs are on and
    /// the fixes far enough apart, the table pass, and the fallback search only when the table
    /// leaves `b` unreachable. A predecessor is recorded as `a_base` + its index in `a`.
    /// Returns why the piece must end before `b`, if it must.
    pub(crate) fn step(
        &self,
        a_states: &[State],
        a_base: u32,
        b_states: &mut [State],
        gap: Gap,
        sc: &mut StepScratch,
    ) -> Option<PieceEnd> {
        let Gap { eu, dt, max_sp } = gap;
        let fmm = self.cfg.scoring.is_fmm();
        // The route's last segment is only needed for the U-turn penalty.
        let want_last = self.cfg.scoring.uturn_penalty > 0.0;
        let mut cost_reachable = false;
        if sc.record {
            sc.pairs.clear();
            sc.pairs
                .resize(a_states.len() * b_states.len(), f64::NEG_INFINITY);
        }
        let far = eu >= self.cfg.scoring.route_time_min_gap_m;
        if far && self.cfg.scoring.turn_cost_m > 0.0 {
            let (connected, reachable) = self.turn_pass(a_states, a_base, b_states, gap, sc);
            if connected {
                return None;
            }
            cost_reachable = reachable;
        } else if let Some(w) = self.cost_per_m.as_deref().filter(|_| far) {
            let (connected, reachable) = self.cost_pass(w, a_states, a_base, b_states, gap, sc);
            if connected {
                return None;
            }
            // Nothing within the search bound: the distance table (and fallback) decide.
            cost_reachable = reachable;
        }
        let mut reachable = false;
        let mut connected = false;
        // Table pass, source row outermost: the targets `u(b)` of all candidates of the layer
        // are looked up in the row of `v(a)` together, one binary-search step for every lane at
        // a time, so that their cache misses overlap instead of queueing.
        let (lengths, us, vs) = (self.g.length_m(), self.g.u(), self.g.v());
        let nb = b_states.len();
        sc.best.clear();
        sc.best.resize(nb, (f64::NEG_INFINITY, NO_PREV, f64::NAN));
        sc.lane_t.clear();
        sc.lane_t.extend(
            b_states
                .iter()
                .map(|b| self.routes.key_of(us[b.c.edge as usize])),
        );
        for (a, sa) in a_states.iter().enumerate() {
            if sa.score == f64::NEG_INFINITY {
                continue;
            }
            let src = vs[sa.c.edge as usize];
            let src_key = self.routes.key_of(src);
            let rest_a = lengths[sa.c.edge as usize] - sa.c.offset;
            let row = self.routes.row(self.g, src);
            let row = row.view();
            let (row_t, row_d) = (row.key, row.dist);
            // Prune: tp <= 1, so `b` cannot reach (or tie) its best score through `a` when even
            // tp = 1 falls short; those lookups are skipped (the result is unchanged).
            sc.lane_sel.clear();
            sc.lane_q.clear();
            for (l, sb) in b_states.iter().enumerate() {
                if sc.record || sa.score + sb.log_ep + sb.prior >= sc.best[l].0 {
                    sc.lane_sel.push(l as u32);
                    sc.lane_q.push(sc.lane_t[l]);
                }
            }
            batch_search(row_t, &sc.lane_q, &mut sc.lane_i);
            for j in 0..sc.lane_sel.len() {
                let b = sc.lane_sel[j] as usize;
                let cb = b_states[b].c;
                let stays = sa.c.edge == cb.edge
                    && (sa.c.offset <= cb.offset
                        || sa.c.offset - cb.offset <= self.cfg.reverse_tolerance_m);
                let mut last_edge = NO_EDGE;
                let sp = if stays {
                    (cb.offset - sa.c.offset).max(0.0)
                } else {
                    let d = if sc.lane_q[j] == src_key {
                        0.0
                    } else {
                        match sc.lane_i[j] {
                            NO_ROW => continue,
                            i => {
                                if want_last {
                                    let t = us[cb.edge as usize];
                                    last_edge =
                                        row.prev_edge(self.g, i as usize, t).unwrap_or(NO_EDGE);
                                }
                                row_d[i as usize] as f64
                            }
                        }
                    };
                    d + rest_a + cb.offset
                };
                reachable = true;
                if sp > max_sp {
                    continue;
                }
                let (tp, log_tp) = if !fmm {
                    let l = self.transition_log(&sa.c, &cb, sp, sp, eu, dt, stays, last_edge);
                    (l.exp(), l)
                } else if eu >= sp {
                    // ln(1) = 0: skip the logarithm for the common case sp <= eu.
                    (1.0, 0.0)
                } else {
                    (eu / sp, (eu / sp).ln())
                };
                if sc.record {
                    sc.pairs[a * nb + b] = log_tp;
                }
                let sb = &b_states[b];
                let score = sa.score + log_tp + sb.log_ep + sb.prior;
                let best = &mut sc.best[b];
                // `>=` as FMM: among equal scores the later predecessor wins.
                if score >= best.0 && score > f64::NEG_INFINITY {
                    *best = (score, a_base + a as u32, tp);
                }
            }
        }
        for (st, &best) in b_states.iter_mut().zip(sc.best.iter()) {
            st.score = best.0;
            st.prev = best.1;
            st.tp = best.2;
            st.via_cost = false;
            connected |= best.1 != NO_PREV;
        }
        reachable |= cost_reachable;
        // Fallback pass: only when the table left the layer unreachable.
        if !connected && self.cfg.fallback_delta_m > self.routes.delta_m() {
            let detour_bound = DETOUR_FACTOR * (eu + 2.0 * self.cfg.gps_error_m);
            for (b, st) in b_states.iter_mut().enumerate() {
                let cb = st.c;
                let log_ep = st.log_ep + st.prior;
                let mut best = (f64::NEG_INFINITY, NO_PREV, f64::NAN);
                for (a, sa) in a_states.iter().enumerate() {
                    if sa.score == f64::NEG_INFINITY {
                        continue;
                    }
                    let sp = self.sp_dist(&sa.c, &cb, true, sc);
                    // Beyond FMM the fallback has a cost bound relative to the gap, as the
                    // min-cost search: a 1 km route between fixes 30 m apart is a GPS jump,
                    // better split than joined by a detour.
                    if !sp.is_finite() || (!fmm && sp > detour_bound) {
                        continue;
                    }
                    reachable = true;
                    if sp > max_sp {
                        continue;
                    }
                    let (tp, log_tp) = if fmm {
                        let tp = if eu >= sp { 1.0 } else { eu / sp };
                        (tp, tp.ln())
                    } else {
                        let stays = self.stays(&sa.c, &cb);
                        let l = self.transition_log(&sa.c, &cb, sp, sp, eu, dt, stays, NO_EDGE);
                        (l.exp(), l)
                    };
                    if sc.record {
                        sc.pairs[a * nb + b] = log_tp;
                    }
                    let score = sa.score + log_tp + log_ep;
                    if score >= best.0 && score > f64::NEG_INFINITY {
                        best = (score, a_base + a as u32, tp);
                    }
                }
                st.score = best.0;
                st.prev = best.1;
                st.tp = best.2;
                connected |= best.1 != NO_PREV;
            }
        }
        if connected {
            None
        } else if reachable {
            Some(PieceEnd::TooFast)
        } else {
            Some(PieceEnd::Unreachable)
        }
    }

    /// The best state path through layers `first..=last` (Viterbi's, or the posterior
    /// decoder's), cut into pieces with their `cpath`s.
    fn backtrack(
        &self,
        first: usize,
        last: usize,
        end: PieceEnd,
        ws: &mut Workspace,
    ) -> Vec<Piece> {
        let chain = match self.posterior_chain(first, last, ws) {
            Some(c) => c,
            None => Self::viterbi_chain(first, last, ws),
        };
        self.pieces_of(&chain, last + 1 - chain.len(), end, ws)
    }

    /// Viterbi's path through layers `first..=last`: `(state, tp into it)` per layer.
    fn viterbi_chain(first: usize, last: usize, ws: &Workspace) -> Vec<(u32, f64)> {
        let (l0, l1) = (ws.layer_off[last], ws.layer_off[last + 1]);
        let mut best = l0;
        for s in l0..l1 {
            if ws.states[s].score > ws.states[best].score {
                best = s;
            }
        }
        let m = last - first + 1;
        let mut chain = Vec::with_capacity(m);
        let mut cur = best as u32;
        for _ in 0..m {
            let st = &ws.states[cur as usize];
            chain.push((cur, st.tp));
            if st.prev == NO_PREV {
                break;
            }
            cur = st.prev;
        }
        chain.reverse();
        chain
    }

    /// [`Scoring::posterior_temperature`]: the path through layers `first..=last` (one piece:
    /// every layer after the first is connected to the one before) with the highest sum of
    /// log pairwise posteriors, from the pair transitions the Viterbi steps recorded. `None`
    /// when the decoder is off or no path has a finite posterior (then Viterbi's path is used).
    fn posterior_chain(
        &self,
        first: usize,
        last: usize,
        ws: &Workspace,
    ) -> Option<Vec<(u32, f64)>> {
        let t = self.cfg.scoring.posterior_temperature;
        if t <= 0.0 {
            return None;
        }
        let ninf = f64::NEG_INFINITY;
        let lo = ws.layer_off[first];
        let layer = |j: usize| (ws.layer_off[j] - lo, ws.layer_off[j + 1] - lo);
        let emit = |s: usize| (ws.states[s + lo].log_ep + ws.states[s + lo].prior) / t;
        let pairs = |j: usize| &ws.pairs[ws.pairs_off[j]..];
        let n = ws.layer_off[last + 1] - lo;
        // Forward (sum over predecessors) and backward, in log space.
        let mut alpha = vec![ninf; n];
        let (f0, f1) = layer(first);
        for (s, a) in alpha[f0..f1].iter_mut().enumerate() {
            *a = emit(f0 + s);
        }
        for j in first + 1..=last {
            let ((a0, a1), (b0, b1)) = (layer(j - 1), layer(j));
            let (nb, m) = (b1 - b0, pairs(j));
            for b in 0..nb {
                let acc = log_sum_exp(a1 - a0, |a| alpha[a0 + a] + m[a * nb + b] / t);
                alpha[b0 + b] = acc + emit(b0 + b);
            }
        }
        let mut beta = vec![ninf; n];
        let (z0, z1) = layer(last);
        beta[z0..z1].fill(0.0);
        for j in (first..last).rev() {
            let ((a0, a1), (b0, b1)) = (layer(j), layer(j + 1));
            let (nb, m) = (b1 - b0, pairs(j + 1));
            for a in 0..a1 - a0 {
                beta[a0 + a] = log_sum_exp(nb, |b| m[a * nb + b] / t + emit(b0 + b) + beta[b0 + b]);
            }
        }
        // The connected path of the highest sum, over its transitions, of the log pairwise
        // posterior xi_j(a, b) = alpha_{j-1}(a) + pair(a, b) + emit(b) + beta_j(b) - ln Z: the
        // path score of Viterbi plus the log posterior of each inner fix's candidate (the
        // expected number of right transitions). A one-fix piece takes its best emission.
        let mut delta = vec![ninf; n];
        for s in f0..f1 {
            delta[s] = match (first == last, alpha[s] > ninf) {
                (true, _) => alpha[s],
                (false, true) => 0.0,
                (false, false) => ninf,
            };
        }
        let mut back = vec![NO_PREV; n];
        for j in first + 1..=last {
            let ((a0, a1), (b0, b1)) = (layer(j - 1), layer(j));
            let (nb, m) = (b1 - b0, pairs(j));
            for b in 0..nb {
                let mut best = (ninf, NO_PREV);
                for a in 0..a1 - a0 {
                    let d = delta[a0 + a] + alpha[a0 + a] + m[a * nb + b] / t;
                    // `>=` as the Viterbi step: among equals the later predecessor wins.
                    if d >= best.0 && d > ninf {
                        best = (d, (a0 + a) as u32);
                    }
                }
                delta[b0 + b] = best.0 + emit(b0 + b) + beta[b0 + b];
                back[b0 + b] = best.1;
            }
        }
        let mut cur = (z0..z1).fold(z0, |bi, s| if delta[s] > delta[bi] { s } else { bi });
        if delta[cur] == ninf {
            return None;
        }
        let mut chain = Vec::with_capacity(last + 1 - first);
        for j in (first..=last).rev() {
            let p = back[cur];
            let tp = if j == first {
                f64::NAN
            } else {
                let ((a0, _), (b0, b1)) = (layer(j - 1), layer(j));
                pairs(j)[(p as usize - a0) * (b1 - b0) + (cur - b0)].exp()
            };
            chain.push(((cur + lo) as u32, tp));
            if j > first {
                cur = p as usize;
            }
        }
        chain.reverse();
        Some(chain)
    }

    /// The pieces of a state path `chain` (`(state, tp into it)`) starting at layer `first`.
    fn pieces_of(
        &self,
        chain: &[(u32, f64)],
        first: usize,
        end: PieceEnd,
        ws: &mut Workspace,
    ) -> Vec<Piece> {
        let new_piece = || Piece {
            points: Vec::new(),
            opath: Vec::new(),
            offset: Vec::new(),
            dist: Vec::new(),
            ep: Vec::new(),
            tp: Vec::new(),
            cpath: Vec::new(),
            cpath_index: Vec::new(),
            end,
        };
        let mut pieces = Vec::new();
        let mut piece = new_piece();
        let mut prev: Option<Candidate> = None;
        for (i, &(s, tp)) in chain.iter().enumerate() {
            let st = ws.states[s as usize];
            let mut tp = if i == 0 { f64::NAN } else { tp };
            match prev {
                None => piece.cpath.push(st.c.edge),
                Some(a) if self.stays(&a, &st.c) => {}
                Some(a) => {
                    let mut seg = std::mem::take(&mut piece.cpath);
                    let ok = self.connect_via(&a, &st.c, st.via_cost, &mut ws.step, &mut seg);
                    piece.cpath = seg;
                    if !ok {
                        // Only a table inconsistent with its own distances gets here; a wrong
                        // path is never emitted, the piece is cut instead.
                        piece.end = PieceEnd::Unreachable;
                        pieces.push(std::mem::replace(&mut piece, new_piece()));
                        piece.cpath.push(st.c.edge);
                        tp = f64::NAN;
                    }
                }
            }
            piece.points.push(ws.kept[first + i]);
            piece.opath.push(st.c.edge);
            piece.offset.push(st.c.offset);
            piece.dist.push(st.c.dist);
            piece.ep.push(st.log_ep.exp());
            piece.tp.push(tp);
            piece.cpath_index.push(piece.cpath.len() as u32 - 1);
            prev = Some(st.c);
        }
        pieces.push(piece);
        pieces
    }

    /// Match many trajectories: trajectory `i` is `offsets[i]..offsets[i + 1]` of the columns.
    /// Runs on the current rayon pool; the result does not depend on the number of threads.
    pub fn match_batch(
        &self,
        x: &[f64],
        y: &[f64],
        t: Option<&[f64]>,
        offsets: &[usize],
    ) -> Result<Vec<MatchResult>> {
        check_batch(x, y, t, offsets)?;
        let n_traj = offsets.len().saturating_sub(1);
        Ok((0..n_traj)
            .into_par_iter()
            .with_max_len(16)
            .map_init(Workspace::default, |ws, i| {
                let (a, b) = (offsets[i], offsets[i + 1]);
                let traj = Trajectory {
                    x: &x[a..b],
                    y: &y[a..b],
                    t: t.map(|t| &t[a..b]),
                };
                self.match_one(traj, ws)
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::GraphInput;
    use crate::testutil::lattice;
    use crate::ubodt::{OnDemand, Ubodt};

    struct Fix {
        g: Graph,
        idx: SegmentIndex,
        ub: Ubodt,
    }

    fn fix(delta_m: f64) -> Fix {
        let g = lattice(8, 8, 100.0);
        let idx = SegmentIndex::new(&g);
        let ub = Ubodt::build(&g, delta_m, "lattice").unwrap();
        Fix { g, idx, ub }
    }

    /// A trajectory without timestamps.
    fn xy<'a>(x: &'a [f64], y: &'a [f64]) -> Trajectory<'a> {
        Trajectory { x, y, t: None }
    }

    fn cfg() -> MatchConfig {
        MatchConfig {
            k: 4,
            radius_m: 40.0,
            gps_error_m: 10.0,
            reverse_tolerance_m: 0.0,
            max_speed_mps: 0.0,
            fallback_delta_m: 0.0,
            scoring: Scoring::default(),
        }
    }

    fn edge(g: &Graph, a: u32, b: u32) -> u32 {
        *g.out_segments(a)
            .iter()
            .find(|&&e| g.v()[e as usize] == b)
            .unwrap()
    }

    fn assert_connected(g: &Graph, r: &MatchResult) {
        for p in &r.pieces {
            for w in p.cpath.windows(2) {
                assert!(g.is_successor(w[0], w[1]), "{:?} not connected", p.cpath);
            }
            for (i, &ci) in p.cpath_index.iter().enumerate() {
                assert_eq!(p.cpath[ci as usize], p.opath[i]);
            }
            assert!(p.cpath_index.windows(2).all(|w| w[0] <= w[1]));
        }
    }

    #[test]
    fn batch_search_finds_exactly_the_present_targets() {
        let row: Vec<u32> = (0..300).map(|i| i * 3 + 1).collect();
        for n in [0usize, 1, 2, 7, 300] {
            let r = &row[..n];
            let targets: Vec<u32> = (0..920).collect();
            let mut out = Vec::new();
            batch_search(r, &targets, &mut out);
            for (&t, &o) in targets.iter().zip(&out) {
                match r.binary_search(&t) {
                    Ok(i) => assert_eq!(o as usize, i),
                    Err(_) => assert_eq!(o, NO_ROW),
                }
            }
        }
    }

    #[test]
    fn straight_drive_along_a_street() {
        let f = fix(1000.0);
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        // Drive east along y = 103 (3 m off the row y=100) from x=15 to x=330. (A point right at
        // an intersection ties 8 segments at 3 m, and k=4 may then leave the true ones out.)
        let x: Vec<f64> = (0..10).map(|i| 15.0 + 35.0 * i as f64).collect();
        let y = vec![103.0; 10];
        let mut ws = Workspace::default();
        let r = m.match_one(xy(&x, &y), &mut ws);
        assert_eq!(r.pieces.len(), 1);
        let want: Vec<u32> = (8..12).map(|a| edge(&f.g, a, a + 1)).collect();
        assert_eq!(r.pieces[0].cpath, want);
        assert!(r.status.iter().all(|&s| s == PointStatus::Matched));
        assert_connected(&f.g, &r);
    }

    #[test]
    fn turn_through_unobserved_segments() {
        let f = fix(1000.0);
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        // From segment 0->1 to segment 17->25 (two corners apart): path 0->1->9->17->25.
        let x = [50.0, 100.0 + 2.0, 103.0];
        let y = [2.0, 150.0, 250.0];
        let mut ws = Workspace::default();
        let r = m.match_one(xy(&x, &y), &mut ws);
        let want = vec![
            edge(&f.g, 0, 1),
            edge(&f.g, 1, 9),
            edge(&f.g, 9, 17),
            edge(&f.g, 17, 25),
        ];
        assert_eq!(r.pieces[0].cpath, want);
        assert_eq!(r.pieces[0].cpath_index, vec![0, 2, 3]);
        assert_connected(&f.g, &r);
    }

    #[test]
    fn bad_points_are_skipped_and_reported() {
        let f = fix(1000.0);
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let x = [20.0, f64::NAN, 60.0, 5000.0, 100.0, 140.0, 180.0];
        let y = [1.0, 1.0, 1.0, 5000.0, 1.0, 1.0, 1.0];
        let t = [0.0, 1.0, 2.0, 3.0, 4.0, 3.5, 4.0];
        let mut ws = Workspace::default();
        let r = m.match_one(
            Trajectory {
                x: &x,
                y: &y,
                t: Some(&t),
            },
            &mut ws,
        );
        use PointStatus::*;
        assert_eq!(
            r.status,
            vec![
                Matched,
                BadCoordinate,
                Matched,
                NoCandidate,
                Matched,
                BadTime,
                DuplicateTime
            ]
        );
        assert_eq!(r.pieces.len(), 1);
        assert_eq!(r.pieces[0].points, vec![0, 2, 4]);
        assert_connected(&f.g, &r);
        // Empty, one point, mismatched lengths: no panic.
        assert!(m.match_one(xy(&[], &[]), &mut ws).pieces.is_empty());
        let r = m.match_one(xy(&[20.0], &[1.0]), &mut ws);
        assert_eq!(r.pieces[0].cpath, vec![edge(&f.g, 0, 1)]);
        let r = m.match_one(
            Trajectory {
                x: &[20.0, 30.0],
                y: &[1.0],
                t: None,
            },
            &mut ws,
        );
        assert_eq!(r.status.len(), 1);
    }

    #[test]
    fn a_gap_beyond_delta_splits_and_fallback_joins() {
        let f = fix(250.0);
        let x = [20.0, 60.0, 650.0, 690.0];
        let y = [1.0, 1.0, 1.0, 1.0];
        let mut ws = Workspace::default();
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let r = m.match_one(xy(&x, &y), &mut ws);
        assert_eq!(r.pieces.len(), 2);
        assert_eq!(r.pieces[0].end, PieceEnd::Unreachable);
        assert_eq!(r.pieces[0].points, vec![0, 1]);
        assert_eq!(r.pieces[1].points, vec![2, 3]);
        assert_connected(&f.g, &r);

        let c = MatchConfig {
            fallback_delta_m: 2000.0,
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
        let r = m.match_one(xy(&x, &y), &mut ws);
        assert_eq!(r.pieces.len(), 1);
        let want: Vec<u32> = (0..7).map(|a| edge(&f.g, a, a + 1)).collect();
        assert_eq!(r.pieces[0].cpath, want);
        assert_connected(&f.g, &r);
    }

    #[test]
    fn speed_bound_splits() {
        let f = fix(1000.0);
        let x = [20.0, 60.0, 450.0, 490.0];
        let y = [1.0, 1.0, 1.0, 1.0];
        let t = [0.0, 1.0, 2.0, 3.0];
        let c = MatchConfig {
            max_speed_mps: 50.0,
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
        let mut ws = Workspace::default();
        let r = m.match_one(
            Trajectory {
                x: &x,
                y: &y,
                t: Some(&t),
            },
            &mut ws,
        );
        assert_eq!(r.pieces.len(), 2);
        assert_eq!(r.pieces[0].end, PieceEnd::TooFast);
        let r = m.match_one(xy(&x, &y), &mut ws);
        assert_eq!(r.pieces.len(), 1);
    }

    #[test]
    fn reverse_tolerance_keeps_a_small_backward_jitter_on_the_segment() {
        let f = fix(1000.0);
        let x = [20.0, 60.0, 55.0, 90.0];
        let y = [1.0, 1.0, 1.0, 1.0];
        let tol = MatchConfig {
            reverse_tolerance_m: 10.0,
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, tol).unwrap();
        let mut ws = Workspace::default();
        let r = m.match_one(xy(&x, &y), &mut ws);
        assert_eq!(r.pieces[0].cpath, vec![edge(&f.g, 0, 1)]);
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let r = m.match_one(xy(&x, &y), &mut ws);
        assert_ne!(r.pieces[0].cpath, vec![edge(&f.g, 0, 1)]);
        assert_connected(&f.g, &r);
    }

    #[test]
    fn thinning_drops_fixes_near_the_previous_kept_one_batch_and_online_alike() {
        use crate::online::{OnlineConfig, OnlineMatch};
        let f = fix(1000.0);
        // As the reverse-tolerance test: the fix at 55 is 5 m behind the one at 60, and without
        // a tolerance the path loops round the block to reach it. Thinned at 10 m, it is not
        // matched and the path stays on 0->1. The fix at 72 is 6 m from the one at 66 but 12 m
        // from 60, the previous *kept* fix (66 is thinned too), so it is kept.
        let x = [20.0, 60.0, 55.0, 66.0, 72.0, 90.0];
        let y = [1.0; 6];
        let thin = MatchConfig {
            scoring: Scoring {
                min_step_m: 10.0,
                ..Scoring::default()
            },
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, thin).unwrap();
        let mut ws = Workspace::default();
        let r = m.match_one(xy(&x, &y), &mut ws);
        use PointStatus::{Matched as M, Thinned as T};
        assert_eq!(r.status, vec![M, M, T, T, M, M]);
        assert_eq!(r.pieces.len(), 1);
        assert_eq!(r.pieces[0].points, vec![0, 1, 4, 5]);
        assert_eq!(r.pieces[0].cpath, vec![edge(&f.g, 0, 1)]);
        // The online matcher thins the same fixes and gives the same piece.
        let mut o = OnlineMatch::new(OnlineConfig {
            lag: 10,
            keep_segments: 0,
        })
        .unwrap();
        let online: Vec<PointStatus> = x.iter().map(|&xi| o.push(&m, xi, 1.0, None)).collect();
        assert_eq!(online, r.status);
        assert_eq!(format!("{:?}", o.finish(&m)), format!("{:?}", r.pieces));
        // Off (0), every fix is matched and the backward fix costs a loop; FMM-exact scoring
        // (every term off) still thins: the option chooses fixes, not scores.
        let m0 = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let r0 = m0.match_one(xy(&x, &y), &mut ws);
        assert!(r0.status.iter().all(|&s| s == M));
        assert_ne!(r0.pieces[0].cpath, vec![edge(&f.g, 0, 1)]);
        assert!(m.config().scoring.is_fmm());
        // A first fix is never thinned, and a negative or NaN step is an error.
        let r1 = m.match_one(xy(&x[..1], &y[..1]), &mut ws);
        assert_eq!(r1.status, vec![M]);
        for bad in [-1.0, f64::NAN] {
            let c = MatchConfig {
                scoring: Scoring {
                    min_step_m: bad,
                    ..Scoring::default()
                },
                ..cfg()
            };
            let e = Matcher::new(&f.g, &f.idx, &f.ub, c).err().unwrap();
            assert!(e.to_string().contains("min_step_m"), "{e}");
        }
    }

    #[test]
    fn time_weighted_routes_take_the_fast_street_and_exact_mode_the_short_one() {
        let f = fix(1000.0);
        // Row y = 0 is slow (2 m/s), every other street fast (30 m/s).
        let speeds: Vec<f64> = (0..f.g.n_segments())
            .map(|e| {
                if f.g.u()[e] < 8 && f.g.v()[e] < 8 {
                    2.0
                } else {
                    30.0
                }
            })
            .collect();
        let (x, y) = ([50.0, 650.0], [1.0, 1.0]);
        let mut ws = Workspace::default();
        let exact = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let r = exact.match_one(xy(&x, &y), &mut ws);
        let row0: Vec<u32> = (0..7).map(|a| edge(&f.g, a, a + 1)).collect();
        assert_eq!(r.pieces[0].cpath, row0);
        let timed = MatchConfig {
            scoring: Scoring {
                route_time_weight: 1.0,
                ..Scoring::default()
            },
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, timed)
            .unwrap()
            .with_road_speeds(&speeds)
            .unwrap();
        let r = m.match_one(xy(&x, &y), &mut ws);
        let mut want = vec![edge(&f.g, 0, 1), edge(&f.g, 1, 9)];
        want.extend((9..14).map(|a| edge(&f.g, a, a + 1)));
        want.extend([edge(&f.g, 14, 6), edge(&f.g, 6, 7)]);
        assert_eq!(r.pieces[0].cpath, want);
        assert_connected(&f.g, &r);
        assert!(Matcher::new(&f.g, &f.idx, &f.ub, cfg())
            .unwrap()
            .with_road_speeds(&speeds[1..])
            .is_err());
    }

    #[test]
    fn turn_cost_takes_the_route_with_one_turn_among_equal_lengths() {
        // From the street x = 0 heading north to the row y = 300 heading east: every route of
        // the lattice between them is 500 m; only north-then-east has a single (right-angle)
        // turn, and the shortest-path tie-break takes another.
        let f = fix(1000.0);
        let (x, y) = ([1.0, 350.0], [50.0, 301.0]);
        let mut want = vec![edge(&f.g, 0, 8), edge(&f.g, 8, 16), edge(&f.g, 16, 24)];
        want.extend((24..28).map(|a| edge(&f.g, a, a + 1)));
        let speeds = vec![10.0; f.g.n_segments()];
        let mut ws = Workspace::default();
        let exact = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let plain = exact.match_one(xy(&x, &y), &mut ws);
        assert_eq!(plain.pieces[0].cpath.len(), want.len());
        assert_ne!(
            plain.pieces[0].cpath, want,
            "the tie-break alone finds it: a weak test"
        );
        for route_time_weight in [0.0, 0.5] {
            let c = MatchConfig {
                scoring: Scoring {
                    turn_cost_m: 50.0,
                    route_time_weight,
                    ..Scoring::default()
                },
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c)
                .unwrap()
                .with_road_speeds(&speeds)
                .unwrap();
            let r = m.match_one(xy(&x, &y), &mut ws);
            assert_eq!(
                r.pieces[0].cpath, want,
                "route_time_weight {route_time_weight}"
            );
            assert_connected(&f.g, &r);
            let turns: f64 = want
                .windows(2)
                .map(|w| turn_route::turn_angle(&f.g, w[0], w[1]))
                .sum();
            assert!(
                (turns - std::f64::consts::FRAC_PI_2).abs() < 1e-9,
                "{turns}"
            );
        }
    }

    /// Random walks of `n` fixes about `step` m apart on the 8 x 8 lattice (jittered by a
    /// few metres), as one batch.
    fn random_walks(
        seed: u64,
        trips: usize,
        n: usize,
        step: f64,
    ) -> (Vec<f64>, Vec<f64>, Vec<usize>) {
        let mut r = crate::testutil::Rng(seed);
        let (mut x, mut y, mut off) = (Vec::new(), Vec::new(), vec![0usize]);
        for _ in 0..trips {
            let (mut px, mut py) = (100.0 + r.f() * 500.0, 100.0 + r.f() * 500.0);
            let dir = r.f() * std::f64::consts::TAU;
            for _ in 0..n {
                let d = dir + (r.f() - 0.5) * 1.5;
                px = (px + step * d.cos()).clamp(0.0, 700.0);
                py = (py + step * d.sin()).clamp(0.0, 700.0);
                x.push(px + (r.f() - 0.5) * 16.0);
                y.push(py + (r.f() - 0.5) * 16.0);
            }
            off.push(x.len());
        }
        (x, y, off)
    }

    /// The posterior decoder's path, by brute force over every path of a one-piece lattice:
    /// the pairwise marginals from the sum over all paths, then the connected path of the
    /// highest summed log pairwise marginal. Returns the (edge, offset) of each fix.
    fn brute_posterior(ws: &Workspace, t: f64) -> Vec<(u32, f64)> {
        let n_layers = ws.layer_off.len() - 1;
        let size = |j: usize| ws.layer_off[j + 1] - ws.layer_off[j];
        let emit = |j: usize, s: usize| {
            let st = &ws.states[ws.layer_off[j] + s];
            (st.log_ep + st.prior) / t
        };
        let pair = |j: usize, a: usize, b: usize| ws.pairs[ws.pairs_off[j] + a * size(j) + b];
        // Every path (mixed-radix counter), its log weight and whether it is connected.
        let total: usize = (0..n_layers).map(size).product();
        let mut paths = Vec::new();
        for mut code in 0..total {
            let mut p = Vec::with_capacity(n_layers);
            for j in 0..n_layers {
                p.push(code % size(j));
                code /= size(j);
            }
            let mut w = emit(0, p[0]);
            for j in 1..n_layers {
                w += pair(j, p[j - 1], p[j]) / t + emit(j, p[j]);
            }
            paths.push((p, w));
        }
        // Pairwise marginals `(j, a, b)` of layers j - 1 and j (and, for one layer, the
        // state marginals as pairs from a dummy state 0).
        let mut marg: HashMap<(usize, usize, usize), f64> = HashMap::new();
        let top = paths.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        for (p, w) in &paths {
            if n_layers == 1 {
                *marg.entry((0, 0, p[0])).or_default() += (w - top).exp();
            }
            for j in 1..n_layers {
                *marg.entry((j, p[j - 1], p[j])).or_default() += (w - top).exp();
            }
        }
        let mut best: Option<(&Vec<usize>, f64)> = None;
        for (p, w) in &paths {
            if *w == f64::NEG_INFINITY {
                continue; // not connected
            }
            let score: f64 = if n_layers == 1 {
                marg[&(0, 0, p[0])].ln()
            } else {
                (1..n_layers).map(|j| marg[&(j, p[j - 1], p[j])].ln()).sum()
            };
            if best.is_none_or(|b| score > b.1 + 1e-9) {
                best = Some((p, score));
            }
        }
        let p = best.unwrap().0;
        (0..n_layers)
            .map(|j| {
                let c = ws.states[ws.layer_off[j] + p[j]].c;
                (c.edge, c.offset)
            })
            .collect()
    }

    #[test]
    fn posterior_decoding_is_the_brute_force_max_pairwise_marginal_path() {
        let f = fix(1000.0);
        let speeds = vec![10.0; f.g.n_segments()];
        let (x, y, off) = random_walks(11, 40, 4, 160.0);
        let mut compared = 0;
        let mut differ = 0;
        for (turn_cost_m, t) in [(0.0, 1.0), (0.0, 3.0), (50.0, 1.0)] {
            let c = MatchConfig {
                k: 3,
                scoring: Scoring {
                    turn_cost_m,
                    route_time_min_gap_m: 100.0,
                    uturn_penalty: 2.0,
                    posterior_temperature: t,
                    ..Scoring::default()
                },
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c.clone())
                .unwrap()
                .with_road_speeds(&speeds)
                .unwrap();
            let viterbi = MatchConfig {
                scoring: Scoring {
                    posterior_temperature: 0.0,
                    ..c.scoring
                },
                ..c
            };
            let v = Matcher::new(&f.g, &f.idx, &f.ub, viterbi)
                .unwrap()
                .with_road_speeds(&speeds)
                .unwrap();
            let mut ws = Workspace::default();
            for i in 0..off.len() - 1 {
                let tr = xy(&x[off[i]..off[i + 1]], &y[off[i]..off[i + 1]]);
                let r = m.match_one(tr, &mut ws);
                assert_connected(&f.g, &r);
                let rv = v.match_one(tr, &mut Workspace::default());
                // Same pieces and fixes as Viterbi: only the choice within a piece changes.
                assert_eq!(r.pieces.len(), rv.pieces.len());
                for (p, q) in r.pieces.iter().zip(&rv.pieces) {
                    assert_eq!((&p.points, p.end), (&q.points, q.end));
                }
                if r.pieces.len() != 1 || r.pieces[0].points.len() != ws.kept.len() {
                    continue;
                }
                let want = brute_posterior(&ws, t);
                let p = &r.pieces[0];
                let got: Vec<(u32, f64)> = p
                    .opath
                    .iter()
                    .copied()
                    .zip(p.offset.iter().copied())
                    .collect();
                assert_eq!(
                    got, want,
                    "trip {i}, turn cost {turn_cost_m}, temperature {t}"
                );
                compared += 1;
                differ += usize::from(p.opath != rv.pieces[0].opath);
            }
        }
        assert!(compared >= 60, "{compared} one-piece trips compared");
        assert!(
            differ > 0,
            "the posterior path never differs from Viterbi's: a weak test"
        );
    }

    #[test]
    fn posterior_decoding_tends_to_viterbi_at_low_temperature() {
        // The recorded pair transitions and the unpruned steps reproduce Viterbi's scores: at a
        // temperature near 0 the max-marginal path is Viterbi's (table, min-cost and fallback
        // steps alike).
        let f = fix(300.0);
        let speeds = vec![10.0; f.g.n_segments()];
        let (x, y, off) = random_walks(5, 40, 6, 140.0);
        for (turn_cost_m, route_time_weight, fallback_delta_m) in [
            (0.0, 0.0, 0.0),
            (40.0, 0.0, 0.0),
            (0.0, 0.5, 0.0),
            (0.0, 0.0, 2000.0),
        ] {
            let scoring = Scoring {
                turn_cost_m,
                route_time_weight,
                route_time_min_gap_m: 100.0,
                uturn_penalty: 2.0,
                ..Scoring::default()
            };
            let viterbi = MatchConfig {
                fallback_delta_m,
                scoring,
                ..cfg()
            };
            let post = MatchConfig {
                scoring: Scoring {
                    posterior_temperature: 1e-3,
                    ..scoring
                },
                ..viterbi.clone()
            };
            let run = |c: MatchConfig| {
                let m = Matcher::new(&f.g, &f.idx, &f.ub, c)
                    .unwrap()
                    .with_road_speeds(&speeds)
                    .unwrap();
                m.match_batch(&x, &y, None, &off).unwrap()
            };
            let (a, b) = (run(viterbi), run(post));
            for (i, (ra, rb)) in a.iter().zip(&b).enumerate() {
                for (pa, pb) in ra.pieces.iter().zip(&rb.pieces) {
                    assert_eq!(
                        pa.cpath, pb.cpath,
                        "trip {i}, {turn_cost_m} {route_time_weight} {fallback_delta_m}"
                    );
                    for (ta, tb) in pa.tp.iter().zip(&pb.tp) {
                        assert!(ta.is_nan() && tb.is_nan() || (ta - tb).abs() < 1e-12);
                    }
                }
                assert_eq!(ra.pieces.len(), rb.pieces.len());
            }
        }
    }

    #[test]
    fn k_roads_counts_a_two_way_street_once_and_keeps_both_directions() {
        // Two two-way streets 2 and 4 m from the fix, a one-way road 10 m from it.
        let xy = |y: f64| [[-50.0, y], [50.0, y]];
        let (a, b, c) = (xy(2.0), xy(4.0), xy(10.0));
        let g = Graph::new(GraphInput {
            n_nodes: 6,
            u: vec![0, 1, 2, 3, 4],
            v: vec![1, 0, 3, 2, 5],
            length_m: vec![100.0; 5],
            geom_offsets: vec![0, 2, 4, 6, 8, 10],
            xy: vec![a[0], a[1], a[1], a[0], b[0], b[1], b[1], b[0], c[0], c[1]],
            drop_uturns: false,
        })
        .unwrap();
        let idx = SegmentIndex::new(&g);
        let ub = Ubodt::build(&g, 1000.0, "k_roads").unwrap();
        let with = |k_roads: bool| {
            let c = MatchConfig {
                k: 3,
                scoring: Scoring {
                    k_roads,
                    ..Scoring::default()
                },
                ..cfg()
            };
            let m = Matcher::new(&g, &idx, &ub, c).unwrap();
            let mut e: Vec<u32> = m
                .candidates(None, [0.0, 0.0])
                .iter()
                .map(|c| c.edge)
                .collect();
            e.sort_unstable();
            e
        };
        // k = 3 segments: both directions of the nearer street and one of the other.
        assert_eq!(with(false).len(), 3);
        assert!(!with(false).contains(&4));
        // k = 3 roads: both streets with both directions, and the one-way road.
        assert_eq!(with(true), vec![0, 1, 2, 3, 4]);
        // k = 2 roads: the two streets, each with both directions; the one-way road is out.
        let c = MatchConfig {
            k: 2,
            scoring: Scoring {
                k_roads: true,
                ..Scoring::default()
            },
            ..cfg()
        };
        let m = Matcher::new(&g, &idx, &ub, c).unwrap();
        assert_eq!(m.candidates(None, [0.0, 0.0]).len(), 4);
        // A candidate set other than FMM's: not FMM-exact.
        let on = Scoring {
            k_roads: true,
            ..Scoring::default()
        };
        assert!(!on.is_fmm());
    }

    #[test]
    fn sparse_candidates_only_beyond_their_gap() {
        let f = fix(1000.0);
        let c = MatchConfig {
            k: 1,
            scoring: Scoring {
                sparse_k: 4,
                sparse_radius_m: 60.0,
                sparse_gap_m: 200.0,
                ..Scoring::default()
            },
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
        let junction = [105.0, 5.0]; // six segments within 40 m
        let block = [250.0, 250.0]; // 50 m from every street
        let far = Some([600.0, 5.0]);
        assert_eq!(m.candidates(None, junction).len(), 1);
        assert_eq!(m.candidates(Some([150.0, 5.0]), junction).len(), 1);
        assert_eq!(m.candidates(far, junction).len(), 4);
        assert!(m.candidates(Some([250.0, 150.0]), block).is_empty());
        assert_eq!(m.candidates(far, block).len(), 4);
        let bad = MatchConfig {
            scoring: Scoring {
                sparse_k: 2000,
                ..Scoring::default()
            },
            ..cfg()
        };
        let e = Matcher::new(&f.g, &f.idx, &f.ub, bad).err().unwrap();
        assert!(e.to_string().contains("sparse_k = 2000"), "{e}");
    }

    #[test]
    fn gap_scaled_beta_is_the_fixed_beta_of_that_gap() {
        let f = fix(1000.0);
        let (x, y) = ([50.0, 650.0], [1.0, 1.0]); // 600 m apart
        let with = |s: Scoring| {
            let c = MatchConfig {
                scoring: s,
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
            m.match_one(xy(&x, &y), &mut Workspace::default())
        };
        let gap = with(Scoring {
            transition_beta_gap: 0.5,
            ..Scoring::default()
        });
        let fixed = with(Scoring {
            transition_beta_m: 300.0,
            ..Scoring::default()
        });
        assert_eq!(format!("{gap:?}"), format!("{fixed:?}"));
        // The floor: transition_beta_m wins when larger than the scaled gap.
        let floor = with(Scoring {
            transition_beta_m: 300.0,
            transition_beta_gap: 0.1,
            ..Scoring::default()
        });
        assert_eq!(format!("{floor:?}"), format!("{fixed:?}"));
        let s = Scoring {
            transition_beta_m: 50.0,
            transition_beta_gap: 0.2,
            ..Scoring::default()
        };
        assert_eq!((s.beta(1000.0, 0.0), s.beta(100.0, 0.0)), (200.0, 50.0));
    }

    #[test]
    fn newson_krumm_only_from_its_minimum_gap() {
        let f = fix(1000.0);
        // A route of 400 m between fixes 341 m apart: the two transitions differ.
        let (x, y) = ([50.0, 102.0], [1.0, 340.0]);
        let with = |s: Scoring| {
            let c = MatchConfig {
                scoring: s,
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
            m.match_one(xy(&x, &y), &mut Workspace::default())
        };
        let nk = Scoring {
            transition_beta_m: 100.0,
            ..Scoring::default()
        };
        let ratio = with(Scoring::default());
        let all = with(nk);
        assert_ne!(ratio.pieces[0].tp[1], all.pieces[0].tp[1]);
        let gated = |g: f64| {
            with(Scoring {
                transition_beta_min_gap_m: g,
                ..nk
            })
        };
        assert_eq!(format!("{:?}", gated(300.0)), format!("{all:?}"));
        assert_eq!(format!("{:?}", gated(400.0)), format!("{ratio:?}"));
        let s = Scoring {
            transition_beta_m: 50.0,
            transition_beta_gap: 0.2,
            transition_beta_min_gap_m: 500.0,
            ..Scoring::default()
        };
        assert_eq!((s.beta(1000.0, 0.0), s.beta(499.0, 0.0)), (200.0, 0.0));
        let band = Scoring {
            transition_beta_max_gap_m: 1000.0,
            ..s
        };
        assert_eq!(
            (band.beta(999.0, 0.0), band.beta(1000.0, 0.0)),
            (199.8, 0.0)
        );
    }

    /// Two parallel one-way roads of the same length from node 1 to node 2, 20 m apart: a
    /// through road (one segment) and a service road of four segments, with a one-way side
    /// street leaving at each of its three inner nodes (three junctions); an entry segment
    /// into node 1 and an exit out of node 2. Returns the graph, the through segment and the
    /// service road's second segment.
    fn parallel_roads() -> (Graph, u32, u32) {
        let (mut u, mut v, mut xy, mut off) = (vec![], vec![], vec![], vec![0u32]);
        let mut add = |a: u32, b: u32, pts: &[[f64; 2]]| {
            u.push(a);
            v.push(b);
            xy.extend_from_slice(pts);
            off.push(xy.len() as u32);
        };
        add(0, 1, &[[-400.0, 0.0], [0.0, 0.0]]);
        add(
            1,
            2,
            &[[0.0, 0.0], [50.0, 10.0], [1150.0, 10.0], [1200.0, 0.0]],
        );
        add(1, 3, &[[0.0, 0.0], [50.0, -10.0], [300.0, -10.0]]);
        add(3, 4, &[[300.0, -10.0], [600.0, -10.0]]);
        add(4, 5, &[[600.0, -10.0], [900.0, -10.0]]);
        add(5, 2, &[[900.0, -10.0], [1150.0, -10.0], [1200.0, 0.0]]);
        add(2, 6, &[[1200.0, 0.0], [1600.0, 0.0]]);
        for (n, x) in [(3u32, 300.0), (4, 600.0), (5, 900.0)] {
            add(n, n + 4, &[[x, -10.0], [x, -300.0]]);
        }
        let len = off
            .windows(2)
            .map(|w| {
                let p = &xy[w[0] as usize..w[1] as usize];
                p.windows(2)
                    .map(|q| (q[1][0] - q[0][0]).hypot(q[1][1] - q[0][1]))
                    .sum()
            })
            .collect();
        let input = GraphInput {
            n_nodes: 10,
            u,
            v,
            length_m: len,
            geom_offsets: off,
            xy,
            drop_uturns: false,
        };
        (Graph::new(input).unwrap(), 1, 3)
    }

    #[test]
    fn junction_penalty_takes_the_through_road_of_two_parallel_ones() {
        let (g, through, service) = parallel_roads();
        let idx = SegmentIndex::new(&g);
        let ub = Ubodt::build(&g, 3000.0, "parallel").unwrap();
        // The middle fix is 2 m nearer the service road: without the penalty it wins there.
        let (x, y) = ([-200.0, 450.0, 1400.0], [0.0, -2.0, 0.0]);
        let speeds = vec![10.0; g.n_segments()];
        let mut ws = Workspace::default();
        let middle = |scoring: Scoring, ws: &mut Workspace| {
            let c = MatchConfig { scoring, ..cfg() };
            let m = Matcher::new(&g, &idx, &ub, c)
                .unwrap()
                .with_road_speeds(&speeds)
                .unwrap();
            let r = m.match_one(xy(&x, &y), ws);
            assert_eq!(r.pieces.len(), 1);
            assert_connected(&g, &r);
            r.pieces[0].opath[1]
        };
        for (turn_cost_m, route_time_weight) in [(50.0, 0.0), (0.0, 0.5)] {
            let base = Scoring {
                turn_cost_m,
                route_time_weight,
                route_time_min_gap_m: 500.0,
                ..Scoring::default()
            };
            let with = |junction_penalty, route_time_min_gap_m| Scoring {
                junction_penalty,
                route_time_min_gap_m,
                ..base
            };
            let case = format!("turn cost {turn_cost_m}, time weight {route_time_weight}");
            assert_eq!(middle(base, &mut ws), service, "{case}: a weak test");
            assert_eq!(middle(with(0.5, 500.0), &mut ws), through, "{case}");
            // Fixes 650-950 m apart: below a 1 km gap the routes are the table's, no penalty.
            assert_eq!(middle(with(0.5, 1000.0), &mut ws), service, "{case}");
        }
    }

    #[test]
    fn route_shape_prices_how_far_the_route_strays_from_the_line_between_its_candidates() {
        // The turn test's two fixes on the lattice: the one route with a single turn (north,
        // then east) strays furthest at its corner (0, 300) from the line between the
        // candidates (0, 50) and (350, 300); the transition falls by exp(-w x that / the gap).
        let f = fix(1000.0);
        let (x, y) = ([1.0, 350.0], [50.0, 301.0]);
        let speeds = vec![10.0; f.g.n_segments()];
        let mut ws = Workspace::default();
        let run = |route_shape_weight, route_time_min_gap_m, ws: &mut Workspace| {
            let c = MatchConfig {
                scoring: Scoring {
                    turn_cost_m: 50.0,
                    route_time_min_gap_m,
                    route_shape_weight,
                    ..Scoring::default()
                },
                // One candidate per fix: the term re-ranks candidate pairs, and here the value
                // on one route is checked.
                k: 1,
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c)
                .unwrap()
                .with_road_speeds(&speeds)
                .unwrap();
            let r = m.match_one(xy(&x, &y), ws);
            (r.pieces[0].cpath.clone(), r.pieces[0].tp[1])
        };
        let (path, tp) = run(0.0, 0.0, &mut ws);
        let (shaped, tp_shaped) = run(2.0, 0.0, &mut ws);
        assert_eq!(shaped, path);
        assert_eq!(path.len(), 7);
        let (p, q) = ([0.0f64, 50.0f64], [350.0f64, 300.0f64]);
        let d = [q[0] - p[0], q[1] - p[1]];
        let corner = [0.0 - p[0], 300.0 - p[1]];
        let t = (corner[0] * d[0] + corner[1] * d[1]) / (d[0] * d[0] + d[1] * d[1]);
        let lateral = (corner[0] - t * d[0]).hypot(corner[1] - t * d[1]);
        let eu = (350.0f64 - 1.0).hypot(301.0 - 50.0);
        let want = tp * (-2.0 * lateral / eu).exp();
        assert!((tp_shaped - want).abs() < 1e-12, "{tp_shaped} vs {want}");
        assert!(tp_shaped < tp);
        // Below route_time_min_gap_m the table's routes are scored, without the term.
        assert_eq!(run(2.0, 1000.0, &mut ws), run(0.0, 1000.0, &mut ws));
    }

    #[test]
    fn huber_emission_lets_the_routes_decide_for_a_far_fix() {
        let f = fix(1000.0);
        // Driving east along y = 0; the middle fix is 30 m north of it and 25 m east of the
        // street x = 100. The Gaussian (sigma 10 m) prefers that street by 1.4 nats, more
        // than the detour through it costs (0.8); with Huber's tail from 10 m the two
        // candidates differ by 0.5 nats and the straight drive wins.
        let (x, y) = ([10.0, 125.0, 290.0], [0.0, 30.0, 0.0]);
        let run = |h: f64| {
            let c = MatchConfig {
                scoring: Scoring {
                    emission_huber_m: h,
                    ..Scoring::default()
                },
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
            m.match_one(xy(&x, &y), &mut Workspace::default())
        };
        let (g, huber) = (&f.g, run(10.0));
        let vertical = [edge(g, 1, 9), edge(g, 9, 1)];
        assert!(vertical.contains(&run(0.0).pieces[0].opath[1]));
        assert_eq!(huber.pieces[0].opath[1], edge(g, 1, 2));
        assert_eq!(
            huber.pieces[0].cpath,
            vec![edge(g, 0, 1), edge(g, 1, 2), edge(g, 2, 3)]
        );
        // Beyond every candidate's distance (the radius) it is the Gaussian.
        assert_eq!(format!("{:?}", run(40.0)), format!("{:?}", run(0.0)));
        // The tail is the Gaussian's tangent at the threshold: continuous, same slope.
        let m = Matcher::new(
            &f.g,
            &f.idx,
            &f.ub,
            MatchConfig {
                scoring: Scoring {
                    emission_huber_m: 10.0,
                    ..Scoring::default()
                },
                ..cfg()
            },
        )
        .unwrap();
        let e = |d: f64| m.log_emission(d);
        assert_eq!((e(0.0), e(5.0), e(10.0)), (0.0, -0.125, -0.5));
        assert!((e(20.0) - -1.5).abs() < 1e-12 && (e(30.0) - -2.5).abs() < 1e-12);
    }

    #[test]
    fn newson_krumm_only_from_its_minimum_time_gap() {
        let f = fix(1000.0);
        // The fixes and route of `newson_krumm_only_from_its_minimum_gap`, 30 s apart.
        let (x, y, t) = ([50.0, 102.0], [1.0, 340.0], [0.0, 30.0]);
        let with = |s: Scoring, t: Option<&[f64]>| {
            let c = MatchConfig {
                scoring: s,
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
            let traj = Trajectory { x: &x, y: &y, t };
            format!("{:?}", m.match_one(traj, &mut Workspace::default()))
        };
        let nk = Scoring {
            transition_beta_m: 100.0,
            ..Scoring::default()
        };
        let gated = |dt: f64| Scoring {
            transition_beta_min_dt_s: dt,
            ..nk
        };
        let ratio = with(Scoring::default(), Some(&t));
        let all = with(nk, Some(&t));
        assert_ne!(ratio, all);
        // 30 s apart: at a 30 s gate NK applies; at 31 s, and without timestamps, FMM's ratio.
        assert_eq!(with(gated(30.0), Some(&t)), all);
        assert_eq!(with(gated(31.0), Some(&t)), ratio);
        let ratio_untimed = with(Scoring::default(), None);
        assert_eq!(with(gated(30.0), None), ratio_untimed);
        assert_eq!(gated(10.0).beta(1000.0, 0.0), 0.0);
        assert_eq!(gated(10.0).beta(1000.0, 10.0), 100.0);
        // beta per second: 10 m/s x 30 s = 300 m over the fixed 100 m; untimed, the fixed one.
        let per_s = Scoring {
            transition_beta_per_s: 10.0,
            ..nk
        };
        assert_eq!(
            (per_s.beta(1000.0, 30.0), per_s.beta(1000.0, 0.0)),
            (300.0, 100.0)
        );
        let only = Scoring {
            transition_beta_per_s: 10.0 / 3.0,
            ..Scoring::default()
        };
        assert!((only.beta(1000.0, 30.0) - 100.0).abs() < 1e-9);
        assert_eq!(only.beta(1000.0, 0.0), 0.0);
        assert_eq!(with(only, None), ratio_untimed);
        assert_ne!(with(only, Some(&t)), ratio);
    }

    #[test]
    fn heading_term_is_off_beyond_its_gap() {
        let f = fix(1000.0);
        // Fixes 130 m apart going east along y = 103; candidates on the north-south streets
        // disagree with that heading.
        let x = [101.0, 231.0, 361.0];
        let y = [103.0, 103.0, 103.0];
        let priors = |max_gap: f64| {
            let c = MatchConfig {
                scoring: Scoring {
                    heading_weight: 1.0,
                    heading_max_gap_m: max_gap,
                    ..Scoring::default()
                },
                ..cfg()
            };
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
            let mut ws = Workspace::default();
            m.match_one(xy(&x, &y), &mut ws);
            ws.states.iter().map(|s| s.prior).collect::<Vec<_>>()
        };
        assert!(priors(0.0).iter().any(|&p| p < -0.5));
        assert_eq!(priors(200.0), priors(0.0));
        assert!(priors(100.0).iter().all(|&p| p == 0.0));
    }

    #[test]
    fn class_prior_prefers_the_faster_of_two_equally_near_roads() {
        let f = fix(1000.0);
        // Row y = 100 is fast; a fix at the centre of a cell is 50 m from four streets.
        let speeds: Vec<f64> = (0..f.g.n_segments())
            .map(|e| {
                let (u, v) = (f.g.u()[e], f.g.v()[e]);
                if (8..16).contains(&u) && (8..16).contains(&v) {
                    30.0
                } else {
                    5.0
                }
            })
            .collect();
        let c = MatchConfig {
            k: 8,
            radius_m: 60.0,
            scoring: Scoring {
                class_prior_weight: 1.0,
                ..Scoring::default()
            },
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, c)
            .unwrap()
            .with_road_speeds(&speeds)
            .unwrap();
        let r = m.match_one(xy(&[50.0], &[50.0]), &mut Workspace::default());
        assert_eq!(speeds[r.pieces[0].opath[0] as usize], 30.0);
        // Without speeds the term is off (every candidate scores the same).
        let r = Matcher::new(&f.g, &f.idx, &f.ub, m.config().clone())
            .unwrap()
            .match_one(xy(&[50.0], &[50.0]), &mut Workspace::default());
        assert_eq!(r.pieces[0].ep[0], (-0.5f64 * 25.0).exp());
    }

    #[test]
    fn batch_is_thread_count_invariant() {
        let f = fix(600.0);
        let mut s = 7u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 100_000) as f64 / 100_000.0
        };
        let (mut x, mut y, mut off) = (Vec::new(), Vec::new(), vec![0usize]);
        for _ in 0..60 {
            let n = (rnd() * 12.0) as usize;
            let (mut px, mut py) = (rnd() * 700.0, rnd() * 700.0);
            for _ in 0..n {
                px += rnd() * 60.0 - 30.0;
                py += rnd() * 60.0 - 30.0;
                x.push(px);
                y.push(py);
            }
            off.push(x.len());
        }
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let p1 = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let p3 = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let a = p1.install(|| m.match_batch(&x, &y, None, &off).unwrap());
        let b = p3.install(|| m.match_batch(&x, &y, None, &off).unwrap());
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        for r in &a {
            assert_connected(&f.g, r);
        }
        assert!(m.match_batch(&x, &y[1..], None, &off).is_err());
        assert!(m.match_batch(&x, &y, None, &[0, 5]).is_err());
    }

    #[test]
    fn on_demand_gives_the_same_result_as_the_table_on_random_networks() {
        use crate::testutil::{random_network, Rng};
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        for round in 0..12 {
            let g = random_network(10, 9, 100.0, &mut rng);
            let idx = SegmentIndex::new(&g);
            let delta = 150.0 + rng.f() * 600.0;
            let ub = Ubodt::build(&g, delta, "r").unwrap();
            let (mut x, mut y, mut off) = (Vec::new(), Vec::new(), vec![0usize]);
            for _ in 0..20 {
                let (mut px, mut py) = (rng.f() * 900.0, rng.f() * 800.0);
                for _ in 0..(rng.f() * 25.0) as usize {
                    px += rng.f() * 160.0 - 80.0;
                    py += rng.f() * 160.0 - 80.0;
                    x.push(px);
                    y.push(py);
                }
                off.push(x.len());
            }
            let c = MatchConfig {
                k: 1 + (rng.f() * 6.0) as usize,
                radius_m: 120.0,
                gps_error_m: 10.0 + rng.f() * 40.0,
                reverse_tolerance_m: 0.0,
                max_speed_mps: 0.0,
                fallback_delta_m: if round % 3 == 0 { delta * 2.0 } else { 0.0 },
                scoring: Scoring::default(),
            };
            let od = OnDemand::new(&g, delta).unwrap();
            let a = Matcher::new(&g, &idx, &ub, c.clone()).unwrap();
            let b = Matcher::new(&g, &idx, &od, c).unwrap();
            let ra = a.match_batch(&x, &y, None, &off).unwrap();
            let rb = b.match_batch(&x, &y, None, &off).unwrap();
            // Debug text, not `==`: `tp` starts every piece with NaN.
            assert_eq!(format!("{ra:?}"), format!("{rb:?}"), "round {round}");
            for r in &ra {
                assert_connected(&g, r);
            }
            // Only the sources the job needed were computed.
            assert!(od.n_sources() <= g.n_nodes());
        }
    }

    /// 30 random walks of 2-13 timed fixes in a 1300 x 1100 m box, steps of 150 to
    /// `150 + span` m, 20-80 s apart: `(x, y, t, offsets)` as `match_batch` takes them.
    fn sparse_timed_fixes(
        rng: &mut crate::testutil::Rng,
        span: f64,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<usize>) {
        let (mut x, mut y, mut t, mut off) = (vec![], vec![], vec![], vec![0usize]);
        for _ in 0..30 {
            let (mut px, mut py, mut pt) = (rng.f() * 1300.0, rng.f() * 1100.0, 0.0);
            for _ in 0..(2.0 + rng.f() * 12.0) as usize {
                let (step, angle) = (150.0 + span * rng.f(), rng.f() * std::f64::consts::TAU);
                px = (px + step * angle.cos()).clamp(0.0, 1300.0);
                py = (py + step * angle.sin()).clamp(0.0, 1100.0);
                pt += 20.0 + 60.0 * rng.f();
                x.push(px);
                y.push(py);
                t.push(pt);
            }
            off.push(x.len());
        }
        (x, y, t, off)
    }

    #[test]
    fn shared_rows_and_early_stops_give_the_same_result_on_sparse_fixes() {
        use crate::testutil::{random_network, Rng};
        let mut rng = Rng(0x2545_f491_4f6c_dd1d);
        let mut settled_sum = [0u64; 2];
        let mut fallback_shared = 0;
        for round in 0..8 {
            let g = random_network(14, 12, 100.0, &mut rng);
            let idx = SegmentIndex::new(&g);
            let ub = Ubodt::build(&g, 400.0, "r").unwrap();
            let speeds: Vec<f64> = (0..g.n_segments()).map(|_| 3.0 + 27.0 * rng.f()).collect();
            // Sparse fixes with timestamps: steps of 150-650 m, so that both the time-weighted
            // routes (>= min gap) and the distance table run, and bounds vary step to step.
            let (x, y, t, off) = sparse_timed_fixes(&mut rng, 500.0);
            let c = MatchConfig {
                k: 2 + (rng.f() * 6.0) as usize,
                radius_m: 150.0,
                gps_error_m: 20.0 + rng.f() * 30.0,
                reverse_tolerance_m: 0.0,
                max_speed_mps: 0.0,
                fallback_delta_m: if round % 2 == 0 { 1500.0 } else { 0.0 },
                scoring: Scoring {
                    uturn_penalty: 3.0,
                    route_time_weight: 0.2 + 0.8 * rng.f(),
                    route_time_min_gap_m: 300.0,
                    ..Scoring::default()
                },
            };
            let m = |bytes: usize, stop: Stop| {
                Matcher::new(&g, &idx, &ub, c.clone())
                    .unwrap()
                    .with_road_speeds(&speeds)
                    .unwrap()
                    .with_route_cache(bytes, stop)
            };
            // Today's path: every search to its bound, rows per trajectory.
            let plain = m(0, Stop::Bound);
            let want = format!("{:?}", plain.match_batch(&x, &y, Some(&t), &off).unwrap());
            let [_, _, n_plain, settled_plain, ..] = plain.route_stats();
            assert!(n_plain > 0, "round {round}: no min-cost search ran");
            let early = |slack| Stop::Targets {
                at_least: 0.0,
                slack,
            };
            // Early stops alone, with a large shared cache, and with one small enough to be
            // emptied often.
            for (bytes, stop) in [
                (0, early(1.0)),
                (1 << 30, Stop::Bound),
                (1 << 30, early(1.25)),
                (64 * 16384, early(1.5)),
            ] {
                let fast = m(bytes, stop);
                let got = fast.match_batch(&x, &y, Some(&t), &off).unwrap();
                // Debug text, not `==`: `tp` starts every piece with NaN.
                assert_eq!(
                    format!("{got:?}"),
                    want,
                    "round {round}, {bytes} B, {stop:?}"
                );
                let [lookups, hits, searches, settled, _, _, fallback_hits, ..] =
                    fast.route_stats();
                assert_eq!(lookups, hits + searches);
                fallback_shared += fallback_hits;
                if bytes > 0 {
                    assert!(hits > 0 && searches < n_plain, "round {round}");
                }
                if bytes == 0 {
                    settled_sum[0] += settled_plain;
                    settled_sum[1] += settled;
                }
            }
        }
        assert!(settled_sum[1] < settled_sum[0], "no search stopped early");
        assert!(
            fallback_shared > 0,
            "no fallback row came from the shared cache"
        );
    }

    #[test]
    fn turn_searches_toward_the_winnable_targets_give_the_same_result() {
        use crate::testutil::{random_network, Rng};
        let mut rng = Rng(0x7a3c_11d5_e0b2_4f99);
        let mut settled = [0u64; 2];
        for round in 0..6 {
            let g = random_network(14, 12, 100.0, &mut rng);
            let idx = SegmentIndex::new(&g);
            let ub = Ubodt::build(&g, 400.0, "r").unwrap();
            let speeds: Vec<f64> = (0..g.n_segments()).map(|_| 3.0 + 27.0 * rng.f()).collect();
            // Sparse fixes (steps of 150-800 m, most beyond the 300 m minimum gap) on
            // networks with long and short segments: targets on the source's own segment
            // (`stays`) and targets out of reach both occur.
            let (x, y, t, off) = sparse_timed_fixes(&mut rng, 650.0);
            let c = MatchConfig {
                k: 2 + (rng.f() * 7.0) as usize,
                radius_m: 150.0,
                gps_error_m: 20.0 + rng.f() * 30.0,
                reverse_tolerance_m: if round % 2 == 0 { 0.0 } else { 30.0 },
                max_speed_mps: 0.0,
                fallback_delta_m: 1500.0,
                scoring: Scoring {
                    uturn_penalty: 3.0,
                    route_time_weight: [0.0, 0.5][round % 2],
                    route_time_min_gap_m: 300.0,
                    turn_cost_m: [30.0, 100.0, 100.0][round % 3],
                    posterior_temperature: if round == 5 { 1.0 } else { 0.0 },
                    ..Scoring::default()
                },
            };
            let mut got = Vec::new();
            for (i, all) in [true, false].into_iter().enumerate() {
                let m = Matcher::new(&g, &idx, &ub, c.clone())
                    .unwrap()
                    .with_road_speeds(&speeds)
                    .unwrap();
                let mut ws = Workspace::default();
                ws.step.turn_all_targets = all;
                let out: Vec<MatchResult> = (0..off.len() - 1)
                    .map(|j| {
                        let (a, b) = (off[j], off[j + 1]);
                        let traj = Trajectory {
                            x: &x[a..b],
                            y: &y[a..b],
                            t: Some(&t[a..b]),
                        };
                        m.match_one(traj, &mut ws)
                    })
                    .collect();
                // Debug text, not `==`: `tp` starts every piece with NaN.
                got.push(format!("{out:?}"));
                let [.., searches, n_settled, bounds, _] = m.route_stats();
                assert!(searches > 0, "round {round}: no turn-priced search ran");
                // the network lower bound is made in the new mode only
                assert_eq!(bounds > 0, !all, "round {round}");
                settled[i] += n_settled;
            }
            assert_eq!(got[0], got[1], "round {round}");
        }
        assert!(
            settled[1] < settled[0],
            "fewer targets settle fewer segments: {settled:?}"
        );
    }

    #[test]
    fn config_and_mismatch_errors() {
        let f = fix(100.0);
        for c in [
            MatchConfig { k: 0, ..cfg() },
            MatchConfig {
                radius_m: f64::NAN,
                ..cfg()
            },
            MatchConfig {
                gps_error_m: 0.0,
                ..cfg()
            },
            MatchConfig {
                reverse_tolerance_m: -1.0,
                ..cfg()
            },
        ] {
            assert!(Matcher::new(&f.g, &f.idx, &f.ub, c).is_err());
        }
        for (name, scoring) in [
            (
                "turn_cost_m",
                Scoring {
                    turn_cost_m: -0.5,
                    ..Scoring::default()
                },
            ),
            (
                "sparse_radius_m",
                Scoring {
                    sparse_radius_m: f64::NAN,
                    ..Scoring::default()
                },
            ),
            (
                "sparse_gap_m",
                Scoring {
                    sparse_gap_m: -1.0,
                    ..Scoring::default()
                },
            ),
            (
                "posterior_temperature",
                Scoring {
                    posterior_temperature: -1.0,
                    ..Scoring::default()
                },
            ),
        ] {
            let c = MatchConfig { scoring, ..cfg() };
            let e = Matcher::new(&f.g, &f.idx, &f.ub, c).err().unwrap();
            assert!(e.to_string().starts_with(name), "{e}");
        }
        let other = lattice(3, 3, 10.0);
        let ub = Ubodt::build(&other, 10.0, "o").unwrap();
        let e = Matcher::new(&f.g, &f.idx, &ub, cfg()).err().unwrap();
        assert_eq!(e.kind, ErrorKind::Mismatch);
    }
}
