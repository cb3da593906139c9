//! Online map matching: an incremental Viterbi that takes one GPS fix at a time.
//!
//! The HMM is the one of [`crate::fmm`] under the same [`MatchConfig`](crate::fmm::MatchConfig)
//! (same candidates, emission, heading term, transition terms and tie rules: the Viterbi step
//! is the batch matcher's own [`Matcher::step`]), but the lattice is kept only for a bounded
//! window of recent fixes, as online matchers in the Barefoot style do. Each
//! [`OnlineMatch::push`] costs one Viterbi step (the transitions from the previous fix's
//! candidates into the new fix's), not a re-match.
//!
//! A fix is *decided* (its segment and the `cpath` up to it are final) in one of two ways:
//!
//! - **convergence**: every live candidate of the newest fix descends from one candidate of
//!   an older fix. That candidate, and everything before it, is then what the batch matcher
//!   chooses too, whatever fixes come later; deciding it changes nothing.
//! - **lag**: a fix more than `lag` fixes older than the newest is decided from the current
//!   best path even when the paths have not converged, and candidates of later fixes that do
//!   not descend from the decision are dropped. This bounds the window (at most `lag + 1`
//!   fixes) and is the only place where the online path can differ from the batch path;
//!   [`OnlineMatch::forced`] counts such decisions.
//!
//! So, after [`OnlineMatch::finish`], the pieces equal the batch matcher's on the same fixes
//! when `forced() == 0` (always true with `lag` at least the number of fixes), and a forced
//! decision can only change fixes within `lag` of the fix that forced it.
//!
//! ```
//! # use roadpred_core::graph::{Graph, GraphInput};
//! # use roadpred_core::spatial::SegmentIndex;
//! # use roadpred_core::ubodt::Ubodt;
//! use roadpred_core::fmm::{MatchConfig, Matcher};
//! use roadpred_core::online::{OnlineConfig, OnlineMatch};
//! let g = Graph::new(GraphInput {
//!     n_nodes: 3,
//!     u: vec![0, 1],
//!     v: vec![1, 2],
//!     length_m: vec![10.0, 10.0],
//!     geom_offsets: vec![0, 2, 4],
//!     xy: vec![[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 0.0]],
//!     drop_uturns: false,
//! })
//! .unwrap();
//! let (idx, ub) = (SegmentIndex::new(&g), Ubodt::build(&g, 100.0, "doc").unwrap());
//! let cfg = MatchConfig {
//!     k: 2,
//!     radius_m: 5.0,
//!     gps_error_m: 2.0,
//!     reverse_tolerance_m: 0.0,
//!     max_speed_mps: 0.0,
//!     fallback_delta_m: 0.0,
//!     scoring: Default::default(),
//! };
//! let m = Matcher::new(&g, &idx, &ub, cfg).unwrap();
//! let mut online = OnlineMatch::new(OnlineConfig { lag: 8, keep_segments: 0 }).unwrap();
//! for x in [2.0, 8.0, 14.0] {
//!     online.push(&m, x, 1.0, None);
//! }
//! assert_eq!(online.current(&m), (vec![0, 1], 1));
//! let pieces = online.finish(&m);
//! assert_eq!(pieces[0].cpath, vec![0, 1]);
//! ```

use std::collections::VecDeque;

use crate::error::{Error, ErrorKind, Result};
use crate::fmm::{Matcher, Piece, PieceEnd, PointStatus, State, StepScratch, NO_PREV};
use crate::spatial::Candidate;

/// Options of an online session.
#[derive(Debug, Clone, PartialEq)]
pub struct OnlineConfig {
    /// Fixes kept undecided behind the newest one; the lattice window holds at most
    /// `lag + 1` fixes.
    pub lag: usize,
    /// Decided `cpath` segments kept per session (older ones, with their points, are
    /// forgotten; 0 keeps everything, as a test against the batch matcher needs).
    pub keep_segments: usize,
}

impl OnlineConfig {
    /// Check every field; the error names the field and its value.
    pub fn validate(&self) -> Result<()> {
        if self.lag == 0 || self.lag > 4096 {
            return Err(Error::new(
                ErrorKind::InvalidValue,
                format!("lag = {} is invalid: must be between 1 and 4096", self.lag),
            ));
        }
        Ok(())
    }
}

/// Fallback and min-cost searches cached per session before the cache is dropped.
const MAX_CACHED_ROWS: usize = 64;

struct Layer {
    point: u32,
    p: [f64; 2],
    t: Option<f64>,
    states: Vec<State>,
}

/// The state of one online trajectory (one vehicle): the lattice window and the decided
/// pieces. It holds no reference to the network; every call takes the [`Matcher`].
pub struct OnlineMatch {
    cfg: OnlineConfig,
    /// Undecided fixes, oldest first; `window[0]` is the last decided fix (one state) when
    /// `anchored`.
    window: VecDeque<Layer>,
    anchored: bool,
    /// Decided pieces; the last one is still growing when `open`.
    pieces: Vec<Piece>,
    open: bool,
    last: Option<Candidate>,
    n_points: u32,
    last_t: f64,
    timed: Option<bool>,
    forced: u64,
    /// Position of the last fix that had candidates (the heading term's displacement), and
    /// whether it was the first such fix (its heading term waits for the next one).
    prev_kept: Option<([f64; 2], bool)>,
    ws: StepScratch,
}

impl OnlineMatch {
    pub fn new(cfg: OnlineConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            window: VecDeque::new(),
            anchored: false,
            pieces: Vec::new(),
            open: false,
            last: None,
            n_points: 0,
            last_t: f64::NEG_INFINITY,
            timed: None,
            forced: 0,
            prev_kept: None,
            ws: StepScratch::default(),
        })
    }

    pub fn config(&self) -> &OnlineConfig {
        &self.cfg
    }

    /// Fixes received so far (every call of [`push`](Self::push)).
    pub fn n_points(&self) -> u32 {
        self.n_points
    }

    /// Fixes decided by the lag bound rather than by convergence.
    pub fn forced(&self) -> u64 {
        self.forced
    }

    /// Fixes in the lattice window (bounded by `lag + 1`).
    pub fn window_len(&self) -> usize {
        self.window.len()
    }

    /// The decided pieces so far (the last may still grow).
    pub fn decided(&self) -> &[Piece] {
        &self.pieces
    }

    /// Add one fix (metric coordinates; `t` in seconds). The first fix decides whether the
    /// session is timed: later fixes then need a time too. Never panics on bad input: such a
    /// fix is skipped and its status says why.
    pub fn push(&mut self, m: &Matcher<'_>, x: f64, y: f64, t: Option<f64>) -> PointStatus {
        let point = self.n_points;
        self.n_points = self.n_points.wrapping_add(1);
        if !(x.is_finite() && y.is_finite()) {
            return PointStatus::BadCoordinate;
        }
        let timed = *self.timed.get_or_insert(t.is_some());
        let t = if timed {
            match t {
                Some(ti) if ti.is_finite() && ti >= self.last_t => {
                    if ti == self.last_t {
                        return PointStatus::DuplicateTime;
                    }
                    Some(ti)
                }
                _ => return PointStatus::BadTime,
            }
        } else {
            None
        };
        // As the batch matcher: a timed fix sets the clock even when it has no candidate.
        if let Some(ti) = t {
            self.last_t = ti;
        }
        let prev = self.prev_kept.map(|(q, _)| q);
        if m.thinned(prev, [x, y]) {
            return PointStatus::Thinned;
        }
        let cands = m.candidates(prev, [x, y]);
        if cands.is_empty() {
            return PointStatus::NoCandidate;
        }
        let mut layer = Layer {
            point,
            p: [x, y],
            t,
            states: cands.into_iter().map(|c| m.state(c)).collect(),
        };
        // The heading term, as the batch matcher: the displacement from the previous kept fix
        // (for the very first kept fix: to the next one, so its term is set now).
        if let Some((q, first)) = self.prev_kept {
            let d = [x - q[0], y - q[1]];
            for st in &mut layer.states {
                st.prior += m.heading_prior(&st.c, d);
            }
            if first {
                if let Some(l0) = self.window.front_mut().filter(|l| l.p == q) {
                    for st in &mut l0.states {
                        st.prior += m.heading_prior(&st.c, d);
                        st.score = st.log_ep + st.prior;
                    }
                }
            }
        }
        self.prev_kept = Some(([x, y], self.prev_kept.is_none()));
        for st in &mut layer.states {
            st.score = st.log_ep + st.prior;
        }
        if let Some(prev) = self.window.back() {
            let gap = m.gap(prev.p, layer.p, prev.t.zip(layer.t));
            if let Some(end) = m.step(&prev.states, 0, &mut layer.states, gap, &mut self.ws) {
                self.decide_all(m, end);
                for st in &mut layer.states {
                    st.score = st.log_ep + st.prior;
                    st.prev = NO_PREV;
                    st.tp = f64::NAN;
                }
            }
        }
        self.window.push_back(layer);
        self.decide_converged(m);
        if self.window.len() > self.cfg.lag + 1 {
            let upto = self.window.len() - 1 - self.cfg.lag;
            let first = usize::from(self.anchored);
            self.forced += (upto + 1 - first) as u64;
            let best = self.best_newest();
            self.decide_upto(m, upto, best);
        }
        self.ws.trim(MAX_CACHED_ROWS);
        self.trim();
        PointStatus::Matched
    }

    /// The best state of the newest fix (the first of equal scores, as the batch backtrack).
    fn best_newest(&self) -> usize {
        let states = &self.window.back().expect("window not empty").states;
        let mut best = 0;
        for (i, s) in states.iter().enumerate() {
            if s.score > states[best].score {
                best = i;
            }
        }
        best
    }

    /// Decide every fix up to the newest one whose candidates all live ones of the newest
    /// fix descend from.
    fn decide_converged(&mut self, m: &Matcher<'_>) {
        let n = self.window.len();
        if n < 2 {
            return;
        }
        let newest = &self.window[n - 1].states;
        let mut live: Vec<u32> = (0..newest.len() as u32)
            .filter(|&i| newest[i as usize].score > f64::NEG_INFINITY)
            .collect();
        let first = usize::from(self.anchored);
        for j in (first..n - 1).rev() {
            let later = &self.window[j + 1].states;
            let mut up: Vec<u32> = live.iter().map(|&i| later[i as usize].prev).collect();
            up.sort_unstable();
            up.dedup();
            if up.contains(&NO_PREV) {
                return;
            }
            if up.len() == 1 {
                // The chain from the newest best state passes through `up[0]` at layer `j`.
                let best = self.best_newest();
                self.decide_upto(m, j, best);
                return;
            }
            live = up;
        }
    }

    /// Decide the fixes `first..=upto` of the window along the chain that ends in state
    /// `from` of the newest fix; `upto` becomes the anchor and fixes before it are dropped.
    fn decide_upto(&mut self, m: &Matcher<'_>, upto: usize, from: usize) {
        let n = self.window.len();
        let mut chain = vec![0u32; n];
        let mut cur = from as u32;
        for j in (0..n).rev() {
            chain[j] = cur;
            cur = self.window[j].states[cur as usize].prev;
            if cur == NO_PREV {
                // Only the first (or anchored) layer has no predecessor.
                break;
            }
        }
        let first = usize::from(self.anchored);
        for (j, &s) in chain.iter().enumerate().take(upto + 1).skip(first) {
            let (point, st) = (self.window[j].point, self.window[j].states[s as usize]);
            self.emit(m, point, &st);
        }
        // Collapse the decided fix to its one state; later states that do not descend from
        // it can no longer be on the path.
        let keep = chain[upto];
        {
            let anchor = &mut self.window[upto];
            let mut st = anchor.states[keep as usize];
            st.prev = NO_PREV;
            anchor.states = vec![st];
        }
        let mut alive: Vec<bool> = Vec::new();
        for j in upto + 1..n {
            let layer = &mut self.window[j];
            let mut next = Vec::with_capacity(layer.states.len());
            for st in &mut layer.states {
                let ok = if j == upto + 1 {
                    st.prev == keep
                } else {
                    st.prev != NO_PREV && alive.get(st.prev as usize).copied().unwrap_or(false)
                };
                if ok && j == upto + 1 {
                    st.prev = 0;
                } else if !ok {
                    st.score = f64::NEG_INFINITY;
                    st.prev = NO_PREV;
                }
                next.push(ok);
            }
            alive = next;
        }
        self.window.drain(..upto);
        self.anchored = true;
    }

    /// Append one decided fix to the open piece (or start one), as the batch backtrack does.
    fn emit(&mut self, m: &Matcher<'_>, point: u32, st: &State) {
        let mut tp = st.tp;
        let fresh = |end| Piece {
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
        match (self.open, self.last) {
            (true, Some(a)) if m.stays(&a, &st.c) => {}
            (true, Some(a)) => {
                let piece = self.pieces.last_mut().expect("open piece");
                let mut seg = std::mem::take(&mut piece.cpath);
                let ok = m.connect_via(&a, &st.c, st.via_cost, &mut self.ws, &mut seg);
                piece.cpath = seg;
                if !ok {
                    piece.end = PieceEnd::Unreachable;
                    let mut p = fresh(PieceEnd::End);
                    p.cpath.push(st.c.edge);
                    self.pieces.push(p);
                    tp = f64::NAN;
                }
            }
            _ => {
                let mut p = fresh(PieceEnd::End);
                p.cpath.push(st.c.edge);
                self.pieces.push(p);
                self.open = true;
                tp = f64::NAN;
            }
        }
        let piece = self.pieces.last_mut().expect("open piece");
        piece.points.push(point);
        piece.opath.push(st.c.edge);
        piece.offset.push(st.c.offset);
        piece.dist.push(st.c.dist);
        piece.ep.push(st.log_ep.exp());
        piece.tp.push(tp);
        piece.cpath_index.push(piece.cpath.len() as u32 - 1);
        self.last = Some(st.c);
    }

    /// Decide the whole window and close the open piece with `end`.
    fn decide_all(&mut self, m: &Matcher<'_>, end: PieceEnd) {
        if !self.window.is_empty() {
            let best = self.best_newest();
            let upto = self.window.len() - 1;
            self.decide_upto(m, upto, best);
        }
        if self.open {
            if let Some(p) = self.pieces.last_mut() {
                p.end = end;
            }
        }
        self.window.clear();
        self.anchored = false;
        self.open = false;
        self.last = None;
    }

    /// Forget decided segments beyond `keep_segments` (whole closed pieces first).
    fn trim(&mut self) {
        let keep = self.cfg.keep_segments;
        if keep == 0 {
            return;
        }
        let total: usize = self.pieces.iter().map(|p| p.cpath.len()).sum();
        if total <= 2 * keep {
            return;
        }
        while self.pieces.len() > 1 {
            let rest: usize = self.pieces[1..].iter().map(|p| p.cpath.len()).sum();
            if rest < keep {
                break;
            }
            self.pieces.remove(0);
        }
        let p = &mut self.pieces[0];
        if p.cpath.len() > keep {
            let cut = p.cpath.len() - keep;
            // Points on the cut segments go with them; a point on the first kept segment stays.
            let drop = p.cpath_index.partition_point(|&ci| (ci as usize) < cut);
            p.cpath.drain(..cut);
            for v in [&mut p.offset, &mut p.dist, &mut p.ep, &mut p.tp] {
                v.drain(..drop);
            }
            p.points.drain(..drop);
            p.opath.drain(..drop);
            p.cpath_index.drain(..drop);
            for ci in &mut p.cpath_index {
                *ci -= cut as u32;
            }
        }
    }

    /// The `cpath` of the current piece as it stands now, and how many of its leading
    /// segments are decided: the decided segments, then the tentative ones of the best path
    /// through the window (these may still change).
    pub fn current(&mut self, m: &Matcher<'_>) -> (Vec<u32>, usize) {
        let mut out = match (self.open, self.pieces.last()) {
            (true, Some(p)) => p.cpath.clone(),
            _ => Vec::new(),
        };
        let decided = out.len();
        let n = self.window.len();
        if n == 0 {
            return (out, decided);
        }
        let mut chain = vec![0u32; n];
        let mut cur = self.best_newest() as u32;
        for j in (0..n).rev() {
            chain[j] = cur;
            cur = self.window[j].states[cur as usize].prev;
            if cur == NO_PREV {
                break;
            }
        }
        let mut last = if self.anchored { self.last } else { None };
        for (j, &s) in chain.iter().enumerate().skip(usize::from(self.anchored)) {
            let st = self.window[j].states[s as usize];
            let c = st.c;
            match last {
                None => out.push(c.edge),
                // Only an inconsistent table fails to connect: the tail then starts afresh.
                Some(a)
                    if !m.stays(&a, &c)
                        && !m.connect_via(&a, &c, st.via_cost, &mut self.ws, &mut out) =>
                {
                    out.push(c.edge)
                }
                _ => {}
            }
            last = Some(c);
        }
        (out, decided)
    }

    /// Decide everything and return all pieces (the session is then empty and can go on).
    pub fn finish(&mut self, m: &Matcher<'_>) -> Vec<Piece> {
        self.decide_all(m, PieceEnd::End);
        std::mem::take(&mut self.pieces)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fmm::{MatchConfig, Scoring, Trajectory, Workspace};
    use crate::graph::Graph;
    use crate::spatial::SegmentIndex;
    use crate::testutil::lattice;
    use crate::ubodt::Ubodt;

    struct Fix {
        g: Graph,
        idx: SegmentIndex,
        ub: Ubodt,
    }

    fn fix(delta: f64) -> Fix {
        let g = lattice(8, 8, 100.0);
        let idx = SegmentIndex::new(&g);
        let ub = Ubodt::build(&g, delta, "lattice").unwrap();
        Fix { g, idx, ub }
    }

    fn cfg() -> MatchConfig {
        MatchConfig {
            k: 4,
            radius_m: 40.0,
            gps_error_m: 10.0,
            reverse_tolerance_m: 0.0,
            max_speed_mps: 0.0,
            fallback_delta_m: 0.0,
            scoring: Default::default(),
        }
    }

    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 % 100_000) as f64 / 100_000.0
        }
    }

    /// Noisy fixes along a random drive over the lattice; now and then a fix far off the
    /// network (no candidate) or a jump to another corner (a break when beyond the UBODT).
    fn drive(rng: &mut Rng, n: usize, noise: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (mut x, mut y, mut t) = (Vec::new(), Vec::new(), Vec::new());
        let (mut px, mut py) = (
            (rng.next() * 7.0).floor() * 100.0,
            (rng.next() * 7.0).floor() * 100.0,
        );
        let mut dir = (rng.next() * 4.0) as u32;
        for i in 0..n {
            if rng.next() < 0.02 {
                px = (rng.next() * 7.0).floor() * 100.0;
                py = (rng.next() * 7.0).floor() * 100.0;
            }
            if rng.next() < 0.25 && (px % 100.0 == 0.0) && (py % 100.0 == 0.0) {
                dir = (rng.next() * 4.0) as u32;
            }
            let (dx, dy) = [(25.0, 0.0), (-25.0, 0.0), (0.0, 25.0), (0.0, -25.0)][dir as usize];
            if !(0.0..=700.0).contains(&(px + dx)) || !(0.0..=700.0).contains(&(py + dy)) {
                dir = (dir + 2) % 4;
            } else {
                px += dx;
                py += dy;
            }
            let jump = if rng.next() < 0.03 { 3000.0 } else { 0.0 };
            x.push(px + (rng.next() - 0.5) * noise + jump);
            y.push(py + (rng.next() - 0.5) * noise);
            t.push(i as f64 * 5.0);
        }
        (x, y, t)
    }

    fn online_pieces(m: &Matcher<'_>, c: OnlineConfig, x: &[f64], y: &[f64]) -> (Vec<Piece>, u64) {
        online_timed(m, c, x, y, None)
    }

    fn online_timed(
        m: &Matcher<'_>,
        c: OnlineConfig,
        x: &[f64],
        y: &[f64],
        t: Option<&[f64]>,
    ) -> (Vec<Piece>, u64) {
        let mut o = OnlineMatch::new(c).unwrap();
        for i in 0..x.len() {
            o.push(m, x[i], y[i], t.map(|t| t[i]));
            assert!(o.window_len() <= o.config().lag + 1);
        }
        let forced = o.forced();
        (o.finish(m), forced)
    }

    #[test]
    fn online_equals_batch_with_a_lag_beyond_the_trace() {
        let mut breaks = 0;
        let with_fallback = MatchConfig {
            fallback_delta_m: 2000.0,
            ..cfg()
        };
        for (delta, c) in [(250.0, cfg()), (250.0, with_fallback), (1000.0, cfg())] {
            let f = fix(delta);
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
            let mut rng = Rng(11);
            let mut ws = Workspace::default();
            for _ in 0..80 {
                let n = 1 + (rng.next() * 60.0) as usize;
                let (x, y, _) = drive(&mut rng, n, 30.0);
                let batch = m.match_one(
                    Trajectory {
                        x: &x,
                        y: &y,
                        t: None,
                    },
                    &mut ws,
                );
                let lag = OnlineConfig {
                    lag: 100,
                    keep_segments: 0,
                };
                let (online, forced) = online_pieces(&m, lag, &x, &y);
                assert_eq!(forced, 0);
                breaks += batch.pieces.len() - 1;
                assert_eq!(format!("{online:?}"), format!("{:?}", batch.pieces));
            }
        }
        assert!(
            breaks > 10,
            "the traces should break now and then ({breaks})"
        );
    }

    /// Road speeds of the lattice: three classes, so that min-cost routes differ from the
    /// shortest ones.
    fn speeds(g: &Graph) -> Vec<f64> {
        (0..g.n_segments())
            .map(|e| [8.0, 14.0, 25.0][e % 3])
            .collect()
    }

    #[test]
    fn online_equals_batch_under_every_transition_term() {
        // Each term of issue 14 alone, then all together as the defaults of
        // `roadpred.matching.MatchConfig` are (U-turn penalty, route time with a minimum gap,
        // fallback), the heading and speed terms on top; timed traces for the speed terms.
        let base = MatchConfig {
            fallback_delta_m: 2000.0,
            max_speed_mps: 40.0,
            ..cfg()
        };
        let terms = [
            Scoring {
                transition_beta_m: 40.0,
                ..Default::default()
            },
            Scoring {
                heading_weight: 1.5,
                ..Default::default()
            },
            Scoring {
                uturn_penalty: 3.0,
                ..Default::default()
            },
            Scoring {
                speed_weight: 2.0,
                ..Default::default()
            },
            Scoring {
                route_time_weight: 0.5,
                route_time_min_gap_m: 30.0,
                ..Default::default()
            },
            Scoring {
                transition_beta_gap: 0.3,
                ..Default::default()
            },
            Scoring {
                heading_weight: 1.0,
                heading_max_gap_m: 45.0,
                ..Default::default()
            },
            Scoring {
                class_prior_weight: 1.0,
                ..Default::default()
            },
            Scoring {
                sparse_k: 9,
                sparse_radius_m: 70.0,
                sparse_gap_m: 40.0,
                ..Default::default()
            },
            Scoring {
                turn_cost_m: 40.0,
                ..Default::default()
            },
            Scoring {
                turn_cost_m: 40.0,
                route_time_weight: 0.5,
                route_time_min_gap_m: 30.0,
                ..Default::default()
            },
            Scoring {
                turn_cost_m: 40.0,
                junction_penalty: 0.5,
                route_time_min_gap_m: 30.0,
                ..Default::default()
            },
            Scoring {
                route_time_weight: 0.5,
                junction_penalty: 0.5,
                route_time_min_gap_m: 30.0,
                ..Default::default()
            },
            Scoring {
                turn_cost_m: 40.0,
                route_shape_weight: 3.0,
                route_time_min_gap_m: 30.0,
                ..Default::default()
            },
            Scoring {
                min_step_m: 40.0,
                ..Default::default()
            },
            Scoring {
                transition_beta_m: 0.0,
                heading_weight: 1.0,
                uturn_penalty: 3.0,
                speed_weight: 1.0,
                route_time_weight: 0.5,
                route_time_min_gap_m: 40.0,
                transition_beta_gap: 0.0,
                heading_max_gap_m: 0.0,
                class_prior_weight: 0.5,
                sparse_k: 8,
                sparse_radius_m: 60.0,
                sparse_gap_m: 45.0,
                turn_cost_m: 30.0,
                transition_beta_min_gap_m: 0.0,
                transition_beta_max_gap_m: 0.0,
                transition_beta_min_dt_s: 0.0,
                transition_beta_per_s: 0.0,
                emission_huber_m: 0.0,
                junction_penalty: 0.3,
                route_shape_weight: 2.0,
                min_step_m: 20.0,
                // A decoder of the whole trip, not a term: online sessions decode with Viterbi.
                posterior_temperature: 0.0,
            },
        ];
        let (mut via_cost, mut breaks, mut differ_from_fmm) = (0, 0, 0);
        for (n_case, scoring) in terms.into_iter().enumerate() {
            let f = fix(250.0);
            let v = speeds(&f.g);
            let c = MatchConfig {
                scoring,
                ..base.clone()
            };
            let fmm = Matcher::new(&f.g, &f.idx, &f.ub, base.clone()).unwrap();
            let m = Matcher::new(&f.g, &f.idx, &f.ub, c)
                .unwrap()
                .with_road_speeds(&v)
                .unwrap();
            let mut rng = Rng(100 + n_case as u64);
            let mut ws = Workspace::default();
            for _ in 0..60 {
                let n = 1 + (rng.next() * 60.0) as usize;
                let (x, y, t) = drive(&mut rng, n, 30.0);
                let traj = Trajectory {
                    x: &x,
                    y: &y,
                    t: Some(&t),
                };
                let batch = m.match_one(traj, &mut ws);
                via_cost += ws.states.iter().filter(|s| s.via_cost).count();
                breaks += batch.pieces.len() - 1;
                let plain = fmm.match_one(traj, &mut ws);
                differ_from_fmm += usize::from(plain.pieces != batch.pieces);
                let lag = OnlineConfig {
                    lag: 100,
                    keep_segments: 0,
                };
                let (online, forced) = online_timed(&m, lag, &x, &y, Some(&t));
                assert_eq!(forced, 0);
                assert_eq!(
                    format!("{online:?}"),
                    format!("{:?}", batch.pieces),
                    "case {n_case}: {scoring:?}"
                );
            }
        }
        // The cases must exercise what they claim: min-cost routes, breaks, a different path.
        assert!(via_cost > 20, "via_cost {via_cost}");
        assert!(breaks > 10, "breaks {breaks}");
        assert!(differ_from_fmm > 20, "differ_from_fmm {differ_from_fmm}");
    }

    #[test]
    fn a_dropped_min_cost_row_is_searched_again_with_the_same_route() {
        // A session's row caches are trimmed; the route of a decided transition must not
        // depend on whether its row survived.
        let f = fix(250.0);
        let v = speeds(&f.g);
        let c = MatchConfig {
            scoring: Scoring {
                route_time_weight: 0.8,
                route_time_min_gap_m: 0.0,
                ..Default::default()
            },
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, c)
            .unwrap()
            .with_road_speeds(&v)
            .unwrap();
        let mut rng = Rng(9);
        let (x, y, _) = drive(&mut rng, 200, 10.0);
        let mut ws = Workspace::default();
        let batch = m.match_one(
            Trajectory {
                x: &x,
                y: &y,
                t: None,
            },
            &mut ws,
        );
        let mut o = OnlineMatch::new(OnlineConfig {
            lag: 300,
            keep_segments: 0,
        })
        .unwrap();
        for i in 0..x.len() {
            o.push(&m, x[i], y[i], None);
            o.ws.cost_rows_mut().clear(); // as if every row had been trimmed
        }
        assert_eq!(format!("{:?}", o.finish(&m)), format!("{:?}", batch.pieces));
    }

    #[test]
    fn online_with_a_short_lag_differs_only_where_forced() {
        let f = fix(1000.0);
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let mut rng = Rng(5);
        let mut ws = Workspace::default();
        let (mut same, mut unforced) = (0, 0);
        for _ in 0..80 {
            let (x, y, _) = drive(&mut rng, 40, 30.0);
            let batch = m.match_one(
                Trajectory {
                    x: &x,
                    y: &y,
                    t: None,
                },
                &mut ws,
            );
            let c = OnlineConfig {
                lag: 3,
                keep_segments: 0,
            };
            let (online, forced) = online_pieces(&m, c, &x, &y);
            let equal = format!("{online:?}") == format!("{:?}", batch.pieces);
            if forced == 0 {
                assert!(equal, "no forced decision, yet the paths differ");
                unforced += 1;
            }
            same += usize::from(equal);
            for p in &online {
                for w in p.cpath.windows(2) {
                    assert!(f.g.is_successor(w[0], w[1]));
                }
            }
        }
        // Convergence within 3 fixes is the common case on this lattice.
        assert!(
            unforced > 0 && same >= 60,
            "same = {same}, unforced = {unforced}"
        );
    }

    #[test]
    fn timestamps_speed_bound_and_bad_fixes() {
        let f = fix(1000.0);
        let c = MatchConfig {
            max_speed_mps: 50.0,
            ..cfg()
        };
        let m = Matcher::new(&f.g, &f.idx, &f.ub, c).unwrap();
        let x = [20.0, f64::NAN, 60.0, 5000.0, 450.0, 490.0, 495.0];
        let y = [1.0, 1.0, 1.0, 5000.0, 1.0, 1.0, 1.0];
        let t = [0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 2.5];
        let mut ws = Workspace::default();
        let batch = m.match_one(
            Trajectory {
                x: &x,
                y: &y,
                t: Some(&t),
            },
            &mut ws,
        );
        let mut o = OnlineMatch::new(OnlineConfig {
            lag: 10,
            keep_segments: 0,
        })
        .unwrap();
        let status: Vec<PointStatus> = (0..x.len())
            .map(|i| o.push(&m, x[i], y[i], Some(t[i])))
            .collect();
        assert_eq!(status, batch.status);
        assert_eq!(o.push(&m, 500.0, 1.0, None), PointStatus::BadTime);
        let pieces = o.finish(&m);
        assert_eq!(format!("{pieces:?}"), format!("{:?}", batch.pieces));
        assert_eq!(pieces[0].end, PieceEnd::TooFast);
        assert!(OnlineMatch::new(OnlineConfig {
            lag: 0,
            keep_segments: 0
        })
        .is_err());
    }

    #[test]
    fn memory_stays_bounded_on_a_long_drive() {
        let f = fix(1000.0);
        let m = Matcher::new(&f.g, &f.idx, &f.ub, cfg()).unwrap();
        let mut rng = Rng(3);
        let (x, y, _) = drive(&mut rng, 3000, 20.0);
        let mut o = OnlineMatch::new(OnlineConfig {
            lag: 5,
            keep_segments: 16,
        })
        .unwrap();
        for (&a, &b) in x.iter().zip(&y) {
            o.push(&m, a, b, None);
            let kept: usize = o.decided().iter().map(|p| p.cpath.len()).sum();
            assert!(kept <= 2 * 16 + 8, "kept {kept}");
            assert!(o.window_len() <= 6);
            let cp = o.current(&m).0;
            for w in cp.windows(2) {
                assert!(f.g.is_successor(w[0], w[1]), "{cp:?}");
            }
        }
        for p in o.decided() {
            assert_eq!(p.points.len(), p.cpath_index.len());
            for (i, &ci) in p.cpath_index.iter().enumerate() {
                assert_eq!(p.cpath[ci as usize], p.opath[i]);
            }
        }
    }
}
