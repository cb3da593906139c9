//! Routes that pay for their turns: a bounded Dijkstra over *segments* (edge-based, as
//! Valhalla's and Barefoot's routers), so that a heading change at a junction can cost
//! something. A node-based search (the UBODT, [`crate::route_cost`]) cannot price turns: the
//! cost of leaving a node does not depend on how it was entered, and between two candidates it
//! keeps one route per target node, whatever its turns.
//!
//! The cost of a route from the end of segment `a` to the start of segment `b` is the sum of
//! the segments between (their length times a per-metre cost) plus `turn_cost_m` times the
//! heading change (radians) at every junction, the turns out of `a` and into `b` included.
//! Written by hand: no graph crate in use here does bounded, edge-based searches with a cost
//! on segment pairs.
//!
//! The search is an A* toward its targets. Its lower bound of the cost left is either the
//! straight line to the targets, or, for the searches of one matching step, the exact
//! turn-priced cost to the nearest of the step's targets, from one backward search shared by
//! the step's sources ([`TurnSearch::prepare_bound`]): the turns that the straight line
//! ignores are what makes most of a search's work (proving a target out of reach).

use std::cell::RefCell;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

use crate::graph::Graph;

/// One settled segment: `(segment, cost to its start (turn into it included), distance in
/// metres to its start, the segment before it)`.
pub type TurnRow = (u32, f64, f64, u32);

/// No row (a target not settled; the row before the first segment of a route).
const NO_ROW: u32 = u32::MAX;

/// The settled segments of one search ([`TurnSearch::run`]). Every settled segment has its
/// least cost and the route of the plain Dijkstra (the same tie-breaks); which segments are
/// settled depends on how the search was directed and where it stopped.
#[derive(Debug, Clone, Default)]
pub struct TurnRows {
    /// The bound the search ran to.
    pub bound: f64,
    /// The targets it ran toward (sorted, distinct); empty: undirected, every segment whose
    /// route costs at most `bound` is settled when `complete`.
    pub targets: Vec<u32>,
    /// True when the search ran out of segments within its bound (it did not stop at its
    /// targets): a target not settled costs more than `bound`.
    pub complete: bool,
    /// The settled segments in the order they were settled (not sorted: a search reads only
    /// its targets' rows and the routes back from them, so sorting every row would be wasted).
    pub rows: Vec<TurnRow>,
    /// For each row, the index of the row of the segment before it (`NO_ROW` when that is the
    /// source): the routes are walked back without looking segments up.
    prev_at: Vec<u32>,
    /// For each of `targets`, the index of its row (`NO_ROW`: not settled).
    target_at: Vec<u32>,
}

impl TurnRows {
    /// True when this row gives the same answer as a search to `bound` for each of `targets`.
    pub fn answers(&self, bound: f64, targets: &[u32]) -> bool {
        (self.complete
            && bound <= self.bound
            && (self.targets.is_empty()
                || targets
                    .iter()
                    .all(|t| self.targets.binary_search(t).is_ok())))
            || targets.iter().all(|&t| self.get(t).is_some())
    }

    /// The index in `rows` of segment `e`, if settled: found among the targets by a binary
    /// search, any other segment by a scan.
    fn find(&self, e: u32) -> Option<usize> {
        match self.targets.binary_search(&e) {
            Ok(i) => Some(self.target_at[i])
                .filter(|&r| r != NO_ROW)
                .map(|r| r as usize),
            Err(_) => self.rows.iter().position(|r| r.0 == e),
        }
    }

    /// The entry of segment `e`, if settled.
    pub fn get(&self, e: u32) -> Option<&TurnRow> {
        self.find(e).map(|i| &self.rows[i])
    }

    /// Append the segments strictly between `source` and `target` (in driving order);
    /// `false`, appending nothing, when `target` is not settled.
    pub fn path(&self, source: u32, target: u32, out: &mut Vec<u32>) -> bool {
        let start = out.len();
        let mut at = self.find(target);
        for _ in 0..=self.rows.len() {
            let Some(i) = at else {
                break;
            };
            let prev = self.rows[i].3;
            if prev == source {
                out[start..].reverse();
                return true;
            }
            out.push(prev);
            at = Some(self.prev_at[i])
                .filter(|&r| r != NO_ROW)
                .map(|r| r as usize);
        }
        out.truncate(start);
        false
    }
}

/// Heading change (radians, 0 to pi) from the end of segment `e` into the start of `f`.
pub fn turn_angle(g: &Graph, e: u32, f: u32) -> f64 {
    let (pa, pb) = (g.geometry(e), g.geometry(f));
    let (n, m) = (pa.len(), pb.len());
    if n < 2 || m < 2 {
        return 0.0;
    }
    let d0 = [pa[n - 1][0] - pa[n - 2][0], pa[n - 1][1] - pa[n - 2][1]];
    let d1 = [pb[1][0] - pb[0][0], pb[1][1] - pb[0][1]];
    let cross = d0[0] * d1[1] - d0[1] * d1[0];
    let dot = d0[0] * d1[0] + d0[1] * d1[1];
    cross.atan2(dot).abs()
}

/// Kept of the lower bound of [`TurnTables::metres_per_unit`]: what the goal-directed search
/// gives up so that float rounding can never make it settle in another order than exact
/// arithmetic would (its keys then grow by at least 0.1 % of every segment's length).
const HEURISTIC_MARGIN: f64 = 1.0 - 1e-3;

/// What the turn-priced search needs of a graph, computed once per graph
/// ([`Graph::turn_tables`]).
#[derive(Debug, Clone)]
pub struct TurnTables {
    /// Heading change (radians) of each successor pair, in the order of [`Graph::succ_csr`].
    angle: Vec<f64>,
    /// The same for each predecessor pair `(e, f)` (`e` before `f`), in the order of
    /// [`Graph::pred_csr`] (the backward search of [`TurnSearch::prepare_bound`]).
    pred_angle: Vec<f64>,
    /// The first vertex of every segment.
    start: Vec<[f64; 2]>,
    /// A lower bound, over every successor pair `(e, f)`, of the length of `e` per unit of
    /// straight-line distance from the start of `e` to the start of `f` (less the margin), so
    /// that a route from the start of a segment to the start of another is at least this times
    /// their straight-line distance; 0 when some pair has a zero length over a distance.
    pub metres_per_unit: f64,
}

impl TurnTables {
    pub fn new(g: &Graph) -> Self {
        let (offsets, succ) = g.succ_csr();
        let start: Vec<[f64; 2]> = (0..g.n_segments() as u32)
            .map(|e| g.geometry(e)[0])
            .collect();
        let lengths = g.length_m();
        let mut angle = Vec::with_capacity(succ.len());
        let mut k = f64::INFINITY;
        for e in 0..g.n_segments() {
            for &f in &succ[offsets[e] as usize..offsets[e + 1] as usize] {
                angle.push(turn_angle(g, e as u32, f));
                let d = distance(start[e], start[f as usize]);
                if d > 0.0 {
                    k = k.min(lengths[e] / d);
                }
            }
        }
        let metres_per_unit = if k.is_finite() {
            k * HEURISTIC_MARGIN
        } else {
            0.0
        };
        let (p_offsets, pred) = g.pred_csr();
        let mut pred_angle = Vec::with_capacity(pred.len());
        for f in 0..g.n_segments() {
            for &e in &pred[p_offsets[f] as usize..p_offsets[f + 1] as usize] {
                let i = offsets[e as usize] as usize
                    + g.successors(e)
                        .binary_search(&(f as u32))
                        .expect("a predecessor's successor");
                pred_angle.push(angle[i]);
            }
        }
        Self {
            angle,
            pred_angle,
            start,
            metres_per_unit,
        }
    }
}

/// Ask the CPU to bring `x`'s cache line in ahead of its use (a hint only; nothing off
/// x86-64): a search prefetches the moves of a segment when it queues it, so that they are
/// at hand when it is settled.
#[inline(always)]
fn prefetch<T>(x: &T) {
    // SAFETY: a prefetch is a hint: it reads nothing into the program and cannot fault, and
    // SSE, which it needs, is part of every x86-64 CPU.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
            (x as *const T).cast::<i8>(),
        );
    }
}

/// Straight-line distance (not `hypot`: libm's is several times slower, and the bound's
/// margin covers the rounding).
fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    (dx * dx + dy * dy).sqrt()
}

/// The least cost per metre of `cost_per_m` (1 when `None`): with
/// [`TurnTables::metres_per_unit`], the scale of the search's lower bound.
pub fn least_cost_per_m(cost_per_m: Option<&[f64]>) -> f64 {
    cost_per_m.map_or(1.0, |c| {
        c.iter().fold(f64::INFINITY, |m, &w| m.min(w)).max(0.0)
    })
}

/// What every turn-priced search of one job reads, passed as one: the graph and its
/// [`TurnTables`], the cost per metre of each segment (`None`: 1), its least
/// ([`least_cost_per_m`], the scale of the lower bound) and the cost per radian of turn.
#[derive(Clone, Copy)]
pub struct SearchCtx<'a> {
    pub g: &'a Graph,
    pub tables: &'a TurnTables,
    pub cost_per_m: Option<&'a [f64]>,
    pub least_cost_per_m: f64,
    pub turn_cost_m: f64,
}

impl<'a> SearchCtx<'a> {
    /// The context of `g` with its tables, `least_cost_per_m` given (the caller keeps it).
    pub fn new(
        g: &'a Graph,
        cost_per_m: Option<&'a [f64]>,
        least_cost_per_m: f64,
        turn_cost_m: f64,
    ) -> Self {
        Self {
            g,
            tables: g.turn_tables(),
            cost_per_m,
            least_cost_per_m,
            turn_cost_m,
        }
    }

    /// The context of `g`, its `least_cost_per_m` computed here.
    pub fn of(g: &'a Graph, cost_per_m: Option<&'a [f64]>, turn_cost_m: f64) -> Self {
        Self::new(g, cost_per_m, least_cost_per_m(cost_per_m), turn_cost_m)
    }
}

#[derive(Clone, Copy)]
struct Label {
    cost: f64,
    dist: f64,
    /// The cost of `prev` when it was settled (`-inf`: the source, before any settling);
    /// among equal costs the label from the earliest settled segment wins, as in the plain
    /// Dijkstra that settles in `(cost, segment)` order.
    prev_cost: f64,
    prev: u32,
    /// The index of this segment's row once settled; `NO_ROW` while it is not.
    row: u32,
}

/// Kept of the network lower bound ([`TurnSearch::prepare_bound`]) in the search's keys: as
/// [`HEURISTIC_MARGIN`], so that the float sums of the forward and the backward search, which
/// add the same costs in other orders, cannot make the bound inconsistent (a key then grows by
/// at least 1e-4 of every move's cost).
const NET_MARGIN: f64 = 1.0 - 1e-4;

/// Reusable state of the turn-priced search (one per thread, [`with_search`]): labels by
/// segment, valid for the current search only (`stamp`), and the heap; and the network lower
/// bound of [`Self::prepare_bound`].
pub struct TurnSearch {
    stamp: Vec<u32>,
    label: Vec<Label>,
    epoch: u32,
    /// `(key, cost, segment)` as bits (non-negative `f64`s sort as their bits do).
    heap: BinaryHeap<Reverse<(u64, u64, u32)>>,
    /// The bound's cost from the start of each segment to the start of the nearest target
    /// (turn into it included): labelled where `to_mark` is `2 * to_epoch`, final where it is
    /// `2 * to_epoch + 1` (one small array for both tests: dense in the cache).
    to_cost: Vec<f64>,
    to_mark: Vec<u32>,
    to_epoch: u32,
    /// `(key, cost, segment)` as bits.
    to_heap: BinaryHeap<Reverse<(u64, u64, u32)>>,
    /// The sources' exits (the starts of their successors), for the backward search's own
    /// lower bound.
    to_from: Vec<[f64; 2]>,
    /// The id of the bound held ([`Self::bound_id`]; 0: none).
    to_id: u64,
}

/// The ids of the network bounds made ([`TurnSearch::prepare_bound`]), unique over threads.
static BOUND_IDS: AtomicU64 = AtomicU64::new(1);

impl TurnSearch {
    pub fn new(n_segments: usize) -> Self {
        let blank = Label {
            cost: 0.0,
            dist: 0.0,
            prev_cost: 0.0,
            prev: u32::MAX,
            row: NO_ROW,
        };
        Self {
            stamp: vec![0; n_segments],
            label: vec![blank; n_segments],
            epoch: 0,
            heap: BinaryHeap::new(),
            to_cost: vec![0.0; n_segments],
            to_mark: vec![0; n_segments],
            to_epoch: 0,
            to_heap: BinaryHeap::new(),
            to_from: Vec::new(),
            to_id: 0,
        }
    }

    /// The id of the network bound this state holds (a new one at every
    /// [`Self::prepare_bound`], unique over every thread's state; 0 before the first).
    pub fn bound_id(&self) -> u64 {
        self.to_id
    }

    /// A lower bound, for the searches of one matching step, that sees the network: a
    /// backward turn-priced Dijkstra from `targets` (every target of the step) gives each
    /// segment's least cost from its start to the start of the nearest target, the turns
    /// included. It is directed at the exits of `sources` by their straight-line bound (as
    /// the forward search's) and leaves out every segment whose cost to a target plus that
    /// bound from the nearest source exceeds `bound`: no route from a source to a target
    /// within `bound` passes there. [`Self::run_into`] with `net` then uses these costs as its
    /// lower bound and skips the segments left out, for any source among `sources`, any
    /// targets among `targets` and any bound up to `bound`; until the next call. Returns the
    /// number of segments it settled; [`Self::bound_id`] names the bound.
    pub fn prepare_bound(
        &mut self,
        cx: &SearchCtx,
        sources: &[u32],
        targets: &[u32],
        bound: f64,
    ) -> usize {
        let &SearchCtx {
            g,
            tables,
            cost_per_m,
            least_cost_per_m,
            turn_cost_m,
        } = cx;
        self.to_epoch += 1;
        if self.to_epoch > u32::MAX / 2 - 1 {
            self.to_mark.fill(0);
            self.to_epoch = 1;
        }
        let (labelled, done) = (2 * self.to_epoch, 2 * self.to_epoch + 1);
        self.to_id = BOUND_IDS.fetch_add(1, Relaxed);
        let (offsets, succ) = g.succ_csr();
        self.to_from.clear();
        for &s in sources {
            if let Some(&f) = succ
                .get(offsets[s as usize] as usize..offsets[s as usize + 1] as usize)
                .and_then(|x| x.first())
            {
                self.to_from.push(tables.start[f as usize]);
            }
        }
        // From the exit of a source to the start of `e` a route costs at least `scale` times
        // their straight-line distance (see `TurnTables::metres_per_unit`); along a backward
        // move from `f` to its predecessor `e` this bound falls by at most the move's cost, so
        // the keys below never fall and every segment whose key is within the bound is
        // settled with its least cost.
        // The bound is taken to the circle (`centre`, `radius`) around the exits, as the forward
        // search takes it to the circle around its targets: one square root a move.
        let scale = tables.metres_per_unit * least_cost_per_m;
        let from = &self.to_from;
        let (mut centre, mut radius) = ([0.0, 0.0], 0.0f64);
        for q in from {
            centre[0] += q[0] / from.len() as f64;
            centre[1] += q[1] / from.len() as f64;
        }
        for &q in from {
            radius = radius.max(distance(q, centre));
        }
        let lb = |e: u32| {
            if from.is_empty() {
                f64::INFINITY // no source leaves its segment
            } else {
                scale * (distance(tables.start[e as usize], centre) - radius).max(0.0)
            }
        };
        // a little wider than the forward search's bound: float sums in another order
        let cut = bound * (1.0 + 1e-9) + 1e-9;
        self.to_heap.clear();
        for &t in targets {
            let key = lb(t);
            if key <= cut && self.to_mark[t as usize] != labelled {
                self.to_mark[t as usize] = labelled;
                self.to_cost[t as usize] = 0.0;
                self.to_heap.push(Reverse((key.to_bits(), 0, t)));
            }
        }
        let lengths = g.length_m();
        let (p_offsets, pred) = g.pred_csr();
        let mut settled = 0;
        while let Some(Reverse((_, h, f))) = self.to_heap.pop() {
            let fi = f as usize;
            let hf = self.to_cost[fi];
            if self.to_mark[fi] == done || f64::from_bits(h) > hf {
                continue; // settled, or stale
            }
            self.to_mark[fi] = done;
            settled += 1;
            let (lo, hi) = (p_offsets[fi] as usize, p_offsets[fi + 1] as usize);
            for (&e, &a) in pred[lo..hi].iter().zip(&tables.pred_angle[lo..hi]) {
                let ei = e as usize;
                let mark = self.to_mark[ei];
                if mark == done {
                    continue;
                }
                let w = cost_per_m.map_or(1.0, |c| c[ei]);
                let h = hf + turn_cost_m * a + lengths[ei] * w;
                if mark == labelled && self.to_cost[ei] <= h {
                    continue;
                }
                let key = h + lb(e);
                if key > cut {
                    continue;
                }
                self.to_mark[ei] = labelled;
                self.to_cost[ei] = h;
                let k = p_offsets[ei] as usize;
                if let (Some(x), Some(y)) = (pred.get(k), tables.pred_angle.get(k)) {
                    prefetch(x);
                    prefetch(y);
                }
                self.to_heap.push(Reverse((key.to_bits(), h.to_bits(), e)));
            }
        }
        settled
    }

    /// [`Self::run_into`] into a new [`TurnRows`].
    pub fn run(
        &mut self,
        cx: &SearchCtx,
        source: u32,
        bound: f64,
        targets: &[u32],
        net: Option<u64>,
        stop: impl FnMut(u32, f64, f64) -> bool,
    ) -> TurnRows {
        let mut out = TurnRows::default();
        self.run_into(cx, source, bound, targets, net, &mut out, stop);
        out
    }

    /// The least-cost turn-priced routes from the end of `source` (`cost_per_m[e]` per metre of
    /// segment `e`, 1 when `None`; `turn_cost_m` per radian) to `targets`, up to `bound`: an
    /// A* search toward the targets (a lower bound of the cost left: the straight-line distance
    /// to the circle around their starts, times `least_cost_per_m` (of `cost_per_m`) and
    /// [`TurnTables::metres_per_unit`]) that stops once every target is settled. With no
    /// targets, every segment whose route costs at most `bound` is settled (a plain Dijkstra).
    /// The source itself is settled only when a loop leads back to it. The rows go to `out`
    /// (its buffers are reused). With `net`, the lower bound is instead that of the last
    /// [`Self::prepare_bound`], which sees the network and its turns: its [`Self::bound_id`]
    /// (checked), and its sources, targets and bound must include these.
    ///
    /// Whatever the direction and the stop, each settled segment gets what the plain bounded
    /// Dijkstra settling in `(cost, segment)` order gives it: its least cost, and among routes
    /// of that cost the one whose segment before it was settled first.
    ///
    /// It also stops when `stop(segment, cost, key)` says so, called on every settled segment
    /// (the last target too) with its cost and its search key (the cost plus the lower bound
    /// left; the keys of settled segments never fall, and a target's lower bound is 0).
    #[allow(clippy::too_many_arguments)]
    pub fn run_into(
        &mut self,
        cx: &SearchCtx,
        source: u32,
        bound: f64,
        targets: &[u32],
        net: Option<u64>,
        out: &mut TurnRows,
        mut stop: impl FnMut(u32, f64, f64) -> bool,
    ) {
        let &SearchCtx {
            g,
            tables,
            cost_per_m,
            least_cost_per_m,
            turn_cost_m,
        } = cx;
        let TurnRows {
            targets: left,
            rows: settled,
            prev_at,
            target_at,
            ..
        } = out;
        left.clear();
        left.extend_from_slice(targets);
        left.sort_unstable();
        left.dedup();
        settled.clear();
        prev_at.clear();
        target_at.clear();
        target_at.resize(left.len(), NO_ROW);
        let mut n_left = left.len();
        // The lower bound: `scale` times the distance from a segment's start to the circle
        // (`centre`, `radius`) through the farthest target start.
        if let Some(id) = net {
            assert!(id != 0 && id == self.to_id, "not the network bound held");
        }
        let net = net.is_some();
        let scale = if left.is_empty() || net {
            0.0
        } else {
            tables.metres_per_unit * least_cost_per_m
        };
        let (mut centre, mut radius) = ([0.0, 0.0], 0.0f64);
        if scale > 0.0 {
            for &t in left.iter() {
                let p = tables.start[t as usize];
                centre[0] += p[0];
                centre[1] += p[1];
            }
            centre[0] /= left.len() as f64;
            centre[1] /= left.len() as f64;
            for &t in left.iter() {
                radius = radius.max(distance(tables.start[t as usize], centre));
            }
        }
        let (to_cost, to_mark, to_done) = (&self.to_cost, &self.to_mark, 2 * self.to_epoch + 1);
        let h = |e: u32| {
            if net {
                // +inf: no route to a target within the bound passes `e`
                if to_mark[e as usize] == to_done {
                    to_cost[e as usize] * NET_MARGIN
                } else {
                    f64::INFINITY
                }
            } else if scale > 0.0 {
                scale * (distance(tables.start[e as usize], centre) - radius).max(0.0)
            } else {
                0.0
            }
        };
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 {
            self.stamp.fill(0);
            self.epoch = 1;
        }
        let epoch = self.epoch;
        self.heap.clear();
        let lengths = g.length_m();
        let (offsets, succ) = g.succ_csr();
        let (mut from, mut from_cost, mut base, mut dist) = (source, f64::NEG_INFINITY, 0.0, 0.0);
        let complete = loop {
            let (lo, hi) = (
                offsets[from as usize] as usize,
                offsets[from as usize + 1] as usize,
            );
            for (&f, &a) in succ[lo..hi].iter().zip(&tables.angle[lo..hi]) {
                let c = base + turn_cost_m * a;
                if c > bound {
                    continue;
                }
                let fi = f as usize;
                let fresh = self.stamp[fi] != epoch;
                let l = &mut self.label[fi];
                if fresh {
                    let key = c + h(f);
                    if key > bound {
                        continue; // no target within the bound through `f`
                    }
                    self.stamp[fi] = epoch;
                    let k = offsets[fi] as usize;
                    if let (Some(x), Some(y)) = (succ.get(k), tables.angle.get(k)) {
                        prefetch(x);
                        prefetch(y);
                    }
                    *l = Label {
                        cost: c,
                        dist,
                        prev_cost: from_cost,
                        prev: from,
                        row: NO_ROW,
                    };
                    self.heap.push(Reverse((key.to_bits(), c.to_bits(), f)));
                } else if l.row == NO_ROW
                    && (c < l.cost || (c == l.cost && (from_cost, from) < (l.prev_cost, l.prev)))
                {
                    let pushed = c < l.cost;
                    *l = Label {
                        cost: c,
                        dist,
                        prev_cost: from_cost,
                        prev: from,
                        row: NO_ROW,
                    };
                    if pushed {
                        let key = c + h(f);
                        self.heap.push(Reverse((key.to_bits(), c.to_bits(), f)));
                    }
                }
            }
            let next = loop {
                let Some(Reverse((key, cost, seg))) = self.heap.pop() else {
                    break None;
                };
                let l = &mut self.label[seg as usize];
                if l.row != NO_ROW || f64::from_bits(cost) > l.cost {
                    continue; // stale
                }
                l.row = settled.len() as u32;
                break Some((seg, *l, f64::from_bits(key)));
            };
            let Some((seg, l, key)) = next else {
                break true;
            };
            settled.push((seg, l.cost, l.dist, l.prev));
            // The segment before was settled earlier in this search, unless it is the source
            // (`prev_cost` -inf: the first moves).
            prev_at.push(if l.prev_cost == f64::NEG_INFINITY {
                NO_ROW
            } else {
                self.label[l.prev as usize].row
            });
            let mut all_found = false;
            if n_left > 0 {
                if let Ok(i) = left.binary_search(&seg) {
                    target_at[i] = l.row;
                    n_left -= 1;
                    all_found = n_left == 0;
                }
            }
            // the caller's stop sees every settled segment, the last target's too
            if stop(seg, l.cost, key) || all_found {
                break false;
            }
            let len = lengths[seg as usize];
            let w = cost_per_m.map_or(1.0, |cw| cw[seg as usize]);
            (from, from_cost, base, dist) = (seg, l.cost, l.cost + len * w, l.dist + len);
        };
        out.bound = bound;
        out.complete = complete;
    }
}

thread_local! {
    /// The search state of this thread: labels for every segment of the largest graph searched
    /// here (48 bytes a segment), shared by the trajectories and online sessions the thread
    /// runs rather than kept per session.
    static SEARCH: RefCell<TurnSearch> = RefCell::new(TurnSearch::new(0));
}

/// Run `f` with this thread's [`TurnSearch`], sized for at least `n_segments` (not reentrant).
pub fn with_search<R>(n_segments: usize, f: impl FnOnce(&mut TurnSearch) -> R) -> R {
    SEARCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.stamp.len() < n_segments {
            *s = TurnSearch::new(n_segments);
        }
        f(&mut s)
    })
}

/// [`TurnSearch::run`] with a fresh state and the graph's tables (tests and one-off calls).
pub fn search(
    g: &Graph,
    cost_per_m: Option<&[f64]>,
    turn_cost_m: f64,
    source: u32,
    bound: f64,
    targets: &[u32],
) -> TurnRows {
    let cx = SearchCtx::of(g, cost_per_m, turn_cost_m);
    TurnSearch::new(g.n_segments()).run(&cx, source, bound, targets, None, |_, _, _| false)
}

/// Least turn-priced route costs for a batch of queries (the successor model's `route` group):
/// query `q` asks, from the end of `sources[q]`, for the least cost to the *end node* of each of
/// `targets[target_offsets[q]..target_offsets[q + 1]]`, by whatever segment a route enters that
/// node: 0 when it is the source's own end node, else the minimum over the segments `e` into
/// it of the cost to the start of `e` plus its length (length per metre 1, `turn_cost_m` per radian of every turn from the source's exit
/// into `e`; [`TurnSearch::run`] directed at those segments and bounded by `bounds[q]`). A
/// target whose end costs more than the bound gets `f64::INFINITY`. Out-of-range
/// segments, unsorted offsets and negative or NaN bounds are an [`crate::Error`].
pub fn route_costs(
    g: &Graph,
    turn_cost_m: f64,
    sources: &[u32],
    target_offsets: &[u64],
    targets: &[u32],
    bounds: &[f64],
) -> crate::Result<Vec<f64>> {
    let n = g.n_segments() as u32;
    let bad = |m: String| crate::Error::new(crate::ErrorKind::InvalidInput, m);
    if !(turn_cost_m.is_finite() && turn_cost_m >= 0.0) {
        return Err(bad(format!(
            "turn_cost_m must be finite and >= 0, got {turn_cost_m}"
        )));
    }
    if target_offsets.len() != sources.len() + 1 || bounds.len() != sources.len() {
        return Err(bad(format!(
            "{} sources need {} target offsets and {} bounds, got {} and {}",
            sources.len(),
            sources.len() + 1,
            sources.len(),
            target_offsets.len(),
            bounds.len()
        )));
    }
    if target_offsets[0] != 0
        || target_offsets.windows(2).any(|w| w[0] > w[1])
        || target_offsets[sources.len()] != targets.len() as u64
    {
        return Err(bad(format!(
            "target offsets must rise from 0 to the number of targets ({})",
            targets.len()
        )));
    }
    if let Some(&e) = sources.iter().chain(targets).find(|&&e| e >= n) {
        return Err(bad(format!("segment {e} out of range 0..{n}")));
    }
    if let Some(b) = bounds.iter().find(|b| b.is_nan() || **b < 0.0) {
        return Err(bad(format!("bounds must be >= 0, got {b}")));
    }
    let tables = g.turn_tables();
    let lengths = g.length_m();
    let mut out = vec![f64::INFINITY; targets.len()];
    let mut into: Vec<u32> = Vec::new();
    let cx = SearchCtx::new(g, None, 1.0, turn_cost_m);
    with_search(g.n_segments(), |s| {
        for (q, &src) in sources.iter().enumerate() {
            let (lo, hi) = (target_offsets[q] as usize, target_offsets[q + 1] as usize);
            if lo == hi {
                continue;
            }
            // the segments into the targets' end nodes that can end within the bound: a route
            // to the start of `e` is at least `metres_per_unit` times the straight line there
            // (the search's own lower bound); the others would only make it run to its bound
            let home_xy = *g.geometry(src).last().expect("2 vertices");
            let cut = bounds[q] * (1.0 + 1e-9) + 1e-6;
            into.clear();
            for &t in &targets[lo..hi] {
                into.extend(g.in_segments(g.v()[t as usize]).iter().filter(|&&e| {
                    let e0 = g.geometry(e)[0];
                    tables.metres_per_unit * distance(home_xy, e0) + lengths[e as usize] <= cut
                }));
            }
            // each target's best end cost so far; the search stops once no segment left can
            // improve any: an unsettled target `e` will cost at least the current key (its
            // lower bound is 0, keys never fall), so at least `key + length(e)` at its end
            let home = g.v()[src as usize];
            let tg = &targets[lo..hi];
            let best = &mut out[lo..hi];
            for (o, &t) in best.iter_mut().zip(tg) {
                if g.v()[t as usize] == home {
                    *o = 0.0; // the route back to where the source ends: none needed
                }
            }
            into.sort_unstable();
            into.dedup();
            let mut done_e = vec![false; into.len()];
            s.run(&cx, src, bounds[q], &into, None, |seg, cost, key| {
                if let Ok(i) = into.binary_search(&seg) {
                    done_e[i] = true;
                    let end = g.v()[seg as usize];
                    for (o, &t) in best.iter_mut().zip(tg) {
                        if g.v()[t as usize] == end {
                            *o = o.min(cost + lengths[seg as usize]);
                        }
                    }
                }
                best.iter().zip(tg).all(|(&b, &t)| {
                    g.in_segments(g.v()[t as usize]).iter().all(|&e| {
                        into.binary_search(&e).map_or(true, |i| done_e[i])
                            || key + lengths[e as usize] >= b
                    })
                })
            });
            for o in best.iter_mut() {
                if *o > bounds[q] {
                    *o = f64::INFINITY;
                }
            }
        }
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{lattice, random_network, Rng};
    use std::collections::HashMap;

    /// The search before it was directed (the oracle): a plain bounded Dijkstra over segments
    /// with a `HashMap` of labels, settling in `(cost, segment)` order, run to its bound.
    fn plain_dijkstra(
        g: &Graph,
        cost_per_m: Option<&[f64]>,
        turn_cost_m: f64,
        source: u32,
        bound: f64,
    ) -> HashMap<u32, (f64, f64, u32)> {
        let lengths = g.length_m();
        let mut best: HashMap<u32, (f64, f64, u32, bool)> = HashMap::new();
        let mut heap = BinaryHeap::new();
        let mut out = HashMap::new();
        let (mut from, mut base, mut dist) = (source, 0.0, 0.0);
        loop {
            for &f in g.successors(from) {
                let c = base + turn_cost_m * turn_angle(g, from, f);
                if c > bound {
                    continue;
                }
                let e = best
                    .entry(f)
                    .or_insert((f64::INFINITY, 0.0, u32::MAX, false));
                if !e.3 && c < e.0 {
                    *e = (c, dist, from, false);
                    heap.push(Reverse((c.to_bits(), f)));
                }
            }
            let next = loop {
                let Some(Reverse((c, seg))) = heap.pop() else {
                    break None;
                };
                let e = best.get_mut(&seg).unwrap();
                if e.3 || f64::from_bits(c) > e.0 {
                    continue;
                }
                e.3 = true;
                break Some((seg, *e));
            };
            let Some((seg, (c, d, prev, _))) = next else {
                return out;
            };
            out.insert(seg, (c, d, prev));
            let len = lengths[seg as usize];
            let w = cost_per_m.map_or(1.0, |cw| cw[seg as usize]);
            (from, base, dist) = (seg, c + len * w, d + len);
        }
    }

    /// Every segment the directed search settles has the oracle's entry, bit for bit, and
    /// every target within the bound is settled, with the oracle's route.
    fn check_against_the_oracle(g: &Graph, cost_per_m: Option<&[f64]>, tc: f64, rng: &mut Rng) {
        let n = g.n_segments() as u32;
        let cx = SearchCtx::of(g, cost_per_m, tc);
        let mut s = TurnSearch::new(g.n_segments());
        let (mut targets_seen, mut settled_fast, mut settled_net, mut settled_plain) = (0, 0, 0, 0);
        for _ in 0..60 {
            let source = (rng.f() * n as f64) as u32;
            let bound = 200.0 + 1500.0 * rng.f();
            let want = plain_dijkstra(g, cost_per_m, tc, source, bound);
            // Targets near each other (a layer's candidates: a segment in reach, its
            // neighbours), and now and then one anywhere (mostly out of reach).
            let mut settled: Vec<u32> = want.keys().copied().collect();
            settled.sort_unstable();
            let centre = match settled.len() {
                0 => source,
                m => settled[(rng.f() * m as f64) as usize],
            };
            let mut targets = vec![centre];
            targets.extend(g.successors(centre).iter().take(2));
            targets.extend(g.predecessors(centre).iter().take(2));
            if rng.f() < 0.3 {
                targets.push((rng.f() * n as f64) as u32);
            }
            // The step's bound (`net`) from this source and another, toward these targets
            // and a few more, to a larger bound: a search may use any subset of them.
            let mut all_t = targets.clone();
            all_t.push((rng.f() * n as f64) as u32);
            let other = (rng.f() * n as f64) as u32;
            let step_bound = bound * (1.0 + rng.f());
            let mut n_settled = [0; 2];
            for net in [false, true] {
                if net {
                    s.prepare_bound(&cx, &[other, source], &all_t, step_bound);
                }
                let got = s.run(
                    &cx,
                    source,
                    bound,
                    &targets,
                    net.then(|| s.bound_id()),
                    |_, _, _| false,
                );
                for r in &got.rows {
                    let &(c, d, prev) = want.get(&r.0).expect("settled by the oracle too");
                    assert_eq!(
                        (r.1.to_bits(), r.2.to_bits(), r.3),
                        (c.to_bits(), d.to_bits(), prev),
                        "segment {} from {source}",
                        r.0
                    );
                }
                for &t in &targets {
                    if let Some(&(c, ..)) = want.get(&t) {
                        targets_seen += 1;
                        assert!(
                            got.get(t).is_some_and(|r| r.1 == c),
                            "target {t} from {source}"
                        );
                        let (mut a, mut b) = (Vec::new(), Vec::new());
                        assert!(got.path(source, t, &mut a));
                        let mut cur = t;
                        while want[&cur].2 != source {
                            cur = want[&cur].2;
                            b.push(cur);
                        }
                        b.reverse();
                        assert_eq!(a, b);
                    } else {
                        assert!(got.get(t).is_none_or(|r| r.1 > bound));
                    }
                }
                assert!(got.answers(bound, &targets));
                n_settled[net as usize] = got.rows.len();
            }
            settled_fast += n_settled[0];
            settled_net += n_settled[1];
            settled_plain += want.len();
        }
        assert!(
            targets_seen > 20,
            "a weak test: {targets_seen} targets in reach"
        );
        assert!(
            settled_fast < settled_plain,
            "directed: {settled_fast} settled against {settled_plain}"
        );
        assert!(
            settled_net < settled_fast,
            "network bound: {settled_net} settled against {settled_fast}"
        );
    }

    #[test]
    fn the_directed_search_gives_the_plain_dijkstra_entries() {
        let mut rng = Rng(0x5eed_7a11);
        // The lattice: equal lengths and right angles, so equal-cost routes are everywhere
        // and the tie-breaks must agree too.
        let g = lattice(14, 14, 100.0);
        for tc in [0.0, 100.0] {
            check_against_the_oracle(&g, None, tc, &mut rng);
        }
        for seed in 1..4u64 {
            let mut rng = Rng(0x9e37_79b9 * seed);
            let g = random_network(16, 16, 120.0, &mut rng);
            let costs: Vec<f64> = (0..g.n_segments()).map(|_| 1.0 + 2.0 * rng.f()).collect();
            for tc in [0.0, 30.0, 100.0] {
                check_against_the_oracle(&g, None, tc, &mut rng);
                check_against_the_oracle(&g, Some(&costs), tc, &mut rng);
            }
        }
    }

    #[test]
    fn the_network_bound_is_the_same_across_the_wrap_of_its_marks() {
        // The backward search's marks (labelled `2 * epoch`, final `2 * epoch + 1`) are cleared
        // when the epoch would overflow them: a state that wraps, with marks left from its
        // first epoch, gives the rows of one that never does.
        let mut rng = Rng(0x3a7c_0002);
        let g = random_network(12, 12, 120.0, &mut rng);
        let n = g.n_segments() as u32;
        let (cx, bound) = (SearchCtx::new(&g, None, 1.0, 100.0), 2000.0);
        let mut pick =
            |k: usize| -> Vec<u32> { (0..k).map(|_| (rng.f() * n as f64) as u32 % n).collect() };
        let mut wraps = TurnSearch::new(g.n_segments());
        let mut fresh = TurnSearch::new(g.n_segments());
        let (s0, t0) = (pick(1), pick(4));
        wraps.prepare_bound(&cx, &s0, &t0, bound);
        wraps.to_epoch = u32::MAX / 2 - 4;
        let mut rows_seen = 0;
        for i in 0..10 {
            let (source, targets) = (pick(1)[0], pick(4));
            let mut got = Vec::new();
            for s in [&mut wraps, &mut fresh] {
                s.prepare_bound(&cx, &[source], &targets, bound);
                let id = Some(s.bound_id());
                let r = s.run(&cx, source, bound, &targets, id, |_, _, _| false);
                got.push(r.rows);
            }
            let bits = |r: &TurnRow| (r.0, r.1.to_bits(), r.2.to_bits(), r.3);
            let (a, b): (Vec<_>, Vec<_>) = (
                got[0].iter().map(bits).collect(),
                got[1].iter().map(bits).collect(),
            );
            assert_eq!(a, b, "search {i}");
            rows_seen += a.len();
        }
        assert!(wraps.to_epoch < 10, "not wrapped: epoch {}", wraps.to_epoch);
        assert!(rows_seen > 50, "a weak test: {rows_seen} rows");
    }

    #[test]
    fn turns_cost_and_the_straight_route_wins_among_equal_lengths() {
        let g = lattice(4, 4, 100.0);
        let seg = |a: u32, b: u32| {
            *g.out_segments(a)
                .iter()
                .find(|&&e| g.v()[e as usize] == b)
                .unwrap()
        };
        let (a, b) = (seg(0, 4), seg(7, 11)); // north on x = 0; north on x = 300
        let plain = search(&g, None, 0.0, a, 1000.0, &[]);
        let turned = search(&g, None, 100.0, a, 1000.0, &[]);
        // Without turn costs: 300 m from the end of a (node 4) to the start of b (node 7).
        let r = plain.get(b).unwrap();
        assert!(
            (r.1 - 300.0).abs() < 1e-9 && (r.2 - 300.0).abs() < 1e-9,
            "{r:?}"
        );
        // With them: two right angles (east, then north again) on the same 300 m.
        let r = turned.get(b).unwrap();
        assert!((r.2 - 300.0).abs() < 1e-9, "{r:?}");
        assert!(
            (r.1 - 300.0 - 100.0 * std::f64::consts::PI).abs() < 1e-9,
            "{r:?}"
        );
        let mut path = Vec::new();
        assert!(turned.path(a, b, &mut path));
        // The one route with two turns: east along y = 100 (node 4 to 7), then north.
        assert_eq!(path, vec![seg(4, 5), seg(5, 6), seg(6, 7)]);
        assert!(turned.rows.iter().all(|r| r.1 <= 1000.0));
        assert!(
            turned.rows.len() < plain.rows.len(),
            "turns make routes dearer"
        );
        // Stopped at its target: fewer segments, the same entries for those it settled.
        let early = search(&g, None, 100.0, a, 1000.0, &[b]);
        assert!(early.rows.len() < turned.rows.len() && early.answers(1000.0, &[b]));
        assert!(!early.answers(1000.0, &[seg(15, 14)]));
        // A complete search answers up to its bound, not beyond.
        let short = search(&g, None, 100.0, a, 350.0, &[]);
        let far = seg(15, 14);
        assert!(short.get(far).is_none() && turned.get(far).is_some());
        assert!(short.answers(350.0, &[far]) && !short.answers(1000.0, &[far]));
        for r in &early.rows {
            assert_eq!(Some(r), turned.get(r.0));
        }
    }

    #[test]
    fn route_costs_reach_the_targets_end_node_by_its_cheapest_segment() {
        let g = lattice(6, 6, 100.0);
        let a = g.out_segments(0)[0];
        let full = search(&g, None, 100.0, a, 5000.0, &[]);
        let end_cost = |t: u32| {
            if g.v()[t as usize] == g.v()[a as usize] {
                return 0.0;
            }
            g.in_segments(g.v()[t as usize])
                .iter()
                .filter_map(|&e| full.get(e).map(|r| r.1 + g.length_m()[e as usize]))
                .fold(f64::INFINITY, f64::min)
        };
        let mut far: Vec<u32> = full.rows.iter().map(|r| r.0).take(11).collect();
        // and a segment into the node where `a` ends: reached at no cost
        far.push(
            *g.in_segments(g.v()[a as usize])
                .iter()
                .find(|&&e| e != a)
                .unwrap(),
        );
        let near = &far[..3];
        let targets: Vec<u32> = near.iter().chain(&far).copied().collect();
        let offsets = [0u64, 3, targets.len() as u64];
        let bound = near.iter().map(|&t| end_cost(t)).fold(0.0, f64::max);
        let got = route_costs(&g, 100.0, &[a, a], &offsets, &targets, &[bound, 5000.0]).unwrap();
        for (i, &t) in targets.iter().enumerate() {
            assert_eq!(got[i], end_cost(t), "target {t}");
            // the end node by its cheapest segment: never dearer than through the target itself
            assert!(got[i] <= full.get(t).unwrap().1 + g.length_m()[t as usize]);
        }
        assert!(targets
            .iter()
            .any(|&t| g.v()[t as usize] == g.v()[a as usize]));
        for (i, &t) in targets.iter().enumerate() {
            if g.v()[t as usize] != g.v()[a as usize] {
                assert!(got[i] > 0.0);
            }
        }
        // a bound below a target's cost: infinite
        let b1 = end_cost(near[0]);
        let tight = route_costs(&g, 100.0, &[a], &[0, 3], near, &[b1]).unwrap();
        for (c, &t) in tight.iter().zip(near) {
            assert!(if end_cost(t) <= b1 {
                *c == end_cost(t)
            } else {
                c.is_infinite()
            });
        }
        assert!(tight.iter().any(|c| c.is_infinite()), "{tight:?}");
        assert!(route_costs(&g, 100.0, &[a], &[0, 1], &[u32::MAX], &[1.0]).is_err());
        assert!(route_costs(&g, 100.0, &[a], &[0, 2], &[a], &[1.0]).is_err());
        assert!(route_costs(&g, f64::NAN, &[a], &[0, 0], &[], &[1.0]).is_err());
        assert!(route_costs(&g, 1.0, &[a], &[0, 0], &[], &[-1.0]).is_err());
    }

    #[test]
    fn route_costs_with_the_early_stop_equal_a_full_search_on_random_networks() {
        let mut checked = 0;
        for seed in 1..4u64 {
            let mut rng = Rng(0x51ed_c0de * seed);
            let g = random_network(12, 12, 120.0, &mut rng);
            let n = g.n_segments() as u32;
            for tc in [0.0, 100.0] {
                for _ in 0..20 {
                    let a = (rng.f() * n as f64) as u32 % n;
                    let full = search(&g, None, tc, a, 1e9, &[]);
                    let end_cost = |t: u32| {
                        if g.v()[t as usize] == g.v()[a as usize] {
                            return 0.0;
                        }
                        g.in_segments(g.v()[t as usize])
                            .iter()
                            .filter_map(|&e| full.get(e).map(|r| r.1 + g.length_m()[e as usize]))
                            .fold(f64::INFINITY, f64::min)
                    };
                    let t: Vec<u32> = (0..4).map(|_| (rng.f() * n as f64) as u32 % n).collect();
                    let bound = 300.0 + 1500.0 * rng.f();
                    let got = route_costs(&g, tc, &[a], &[0, 4], &t, &[bound]).unwrap();
                    for (c, &e) in got.iter().zip(&t) {
                        let want = end_cost(e);
                        if want <= bound {
                            assert!(
                                (c - want).abs() < 1e-9,
                                "{c} against {want}: tc {tc} a {a} e {e} bound {bound} home {}",
                                g.v()[a as usize] == g.v()[e as usize]
                            );
                            checked += 1;
                        } else {
                            assert!(c.is_infinite());
                        }
                    }
                }
            }
        }
        assert!(
            checked > 40,
            "a weak test: {checked} targets within their bound"
        );
    }
}
