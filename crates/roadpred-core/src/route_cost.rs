//! A bounded Dijkstra over intersections with per-segment costs, run on demand by the matcher
//! when the transition cost is a mix of distance and travel time (fastmm's FASTEST mode and
//! Valhalla's costing choose routes by time; the UBODT holds distance-shortest paths only).
//!
//! On demand rather than a second, time-weighted table: the cost depends on a matching option
//! (the time weight) and on road speeds that the table does not know, a second table would
//! double the UBODT's memory, and the rows are only needed around the fixes actually matched.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};

use rustc_hash::FxBuildHasher;

use crate::fmm::{batch_search, NO_ROW};
use crate::graph::Graph;
use crate::ubodt::Settled;

/// One settled node: `(node, cost, distance in metres, last segment)`.
pub type CostRow = (u32, f64, f64, u32);

#[derive(Clone, Copy, PartialEq)]
struct Item {
    cost: f64,
    node: u32,
}
impl Eq for Item {}
impl Ord for Item {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on cost, ties by node index (deterministic settling order).
        other
            .cost
            .total_cmp(&self.cost)
            .then_with(|| other.node.cmp(&self.node))
    }
}
impl PartialOrd for Item {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Reusable state of a bounded min-cost search (one per thread).
pub struct CostDijkstra {
    cost: Vec<f64>,
    dist: Vec<f64>,
    prev: Vec<u32>,
    touched: Vec<u32>,
    heap: BinaryHeap<Item>,
}

impl CostDijkstra {
    pub fn new(n_nodes: usize) -> Self {
        Self {
            cost: vec![f64::INFINITY; n_nodes],
            dist: vec![0.0; n_nodes],
            prev: vec![u32::MAX; n_nodes],
            touched: Vec::new(),
            heap: BinaryHeap::new(),
        }
    }

    /// Every node whose min-cost route from `source` costs at most `bound` (source excluded),
    /// sorted by node; segment `e` costs `length_m[e] * cost_per_m[e]`.
    pub fn run(
        &mut self,
        g: &Graph,
        cost_per_m: &[f64],
        source: u32,
        bound: f64,
        out: &mut Vec<CostRow>,
    ) {
        self.run_until(g, cost_per_m, source, bound, &[], Stop::Bound, out);
    }

    /// As [`Self::run`], but stopping early once every node of `targets` (sorted, distinct) is
    /// settled, as `stop` says. Returns the cost up to which `out` is complete (every node
    /// costing at most that is in it): `bound` when the search ran to the bound.
    ///
    /// Stopping early changes no entry: Dijkstra settles nodes in the same (cost, node) order
    /// whatever the bound, so each settled node has the cost, length and last segment of the
    /// full search.
    #[allow(clippy::too_many_arguments)]
    pub fn run_until(
        &mut self,
        g: &Graph,
        cost_per_m: &[f64],
        source: u32,
        bound: f64,
        targets: &[u32],
        stop: Stop,
        out: &mut Vec<CostRow>,
    ) -> f64 {
        out.clear();
        let mut left = targets.iter().filter(|&&t| t != source).count();
        let stop_after = |c: f64| match stop {
            Stop::Bound => bound,
            Stop::Targets { at_least, slack } => bound.min(at_least.max(slack * c)),
        };
        let mut stop_at = if left == 0 { stop_after(0.0) } else { bound };
        let mut complete = bound;
        let (lengths, vs) = (g.length_m(), g.v());
        self.cost[source as usize] = 0.0;
        self.dist[source as usize] = 0.0;
        self.touched.push(source);
        self.heap.push(Item {
            cost: 0.0,
            node: source,
        });
        while let Some(Item { cost, node }) = self.heap.pop() {
            if cost > self.cost[node as usize] {
                continue; // stale entry
            }
            if cost > stop_at {
                complete = cost.next_down(); // every node cheaper than `cost` is settled
                break;
            }
            let d = self.dist[node as usize];
            if node != source {
                out.push((node, cost, d, self.prev[node as usize]));
                if left > 0 && targets.binary_search(&node).is_ok() {
                    left -= 1;
                    if left == 0 {
                        stop_at = stop_after(cost);
                    }
                }
            }
            for &e in g.out_segments(node) {
                let len = lengths[e as usize];
                let nc = cost + len * cost_per_m[e as usize];
                let w = vs[e as usize] as usize;
                if nc <= bound && nc < self.cost[w] {
                    if self.cost[w].is_infinite() {
                        self.touched.push(w as u32);
                    }
                    self.cost[w] = nc;
                    self.dist[w] = d + len;
                    self.prev[w] = e;
                    self.heap.push(Item {
                        cost: nc,
                        node: w as u32,
                    });
                }
            }
        }
        for &t in &self.touched {
            self.cost[t as usize] = f64::INFINITY;
            self.prev[t as usize] = u32::MAX;
        }
        self.touched.clear();
        self.heap.clear();
        out.sort_unstable_by_key(|r| r.0);
        complete
    }
}

/// When [`CostDijkstra::run_until`] stops.
#[derive(Clone, Copy, Debug)]
pub enum Stop {
    /// At the bound.
    Bound,
    /// Once every target is settled, after settling every node up to `at_least` and up to
    /// `slack` times the cost of the last target (so that a later, slightly larger request
    /// for the same source is answered from the row too); at the bound at the latest.
    Targets { at_least: f64, slack: f64 },
}

/// The min-cost rows of one source node, complete for every node whose cost is `<= bound`:
/// one column per field of [`CostRow`], sorted by node. Columns rather than rows: the matcher
/// looks nodes up by binary search, which then probes 4-byte keys instead of 24-byte rows
/// (fewer cache misses; the lookups were the largest cost of a T-Drive-sized job).
pub struct CostRows {
    pub bound: f64,
    pub node: Vec<u32>,
    pub cost: Vec<f64>,
    pub dist: Vec<f64>,
    pub last: Vec<u32>,
}

impl CostRows {
    /// The columns of `rows` (sorted by node, as [`CostDijkstra::run_until`] returns them).
    pub fn new(bound: f64, rows: &[CostRow]) -> Self {
        Self {
            bound,
            node: rows.iter().map(|r| r.0).collect(),
            cost: rows.iter().map(|r| r.1).collect(),
            dist: rows.iter().map(|r| r.2).collect(),
            last: rows.iter().map(|r| r.3).collect(),
        }
    }

    /// The position of `node` in the columns, if settled.
    pub fn find(&self, node: u32) -> Option<usize> {
        self.node.binary_search(&node).ok()
    }

    /// Whether these rows answer a request up to `bound` for `targets` exactly: complete to
    /// the bound, or holding every target (its cost then is exact, within the bound or not).
    pub fn answers(&self, source: u32, bound: f64, targets: &[u32]) -> bool {
        self.locate(source, bound, targets, &mut Vec::new())
    }

    /// [`Self::answers`], finding every target on the way: `found[i]` is the position of
    /// `targets[i]`, or [`NO_ROW`] (one search for the check and the caller's lookups).
    pub fn locate(&self, source: u32, bound: f64, targets: &[u32], found: &mut Vec<u32>) -> bool {
        batch_search(&self.node, targets, found);
        self.bound >= bound
            || targets
                .iter()
                .zip(found.iter())
                .all(|(&t, &i)| t == source || i != NO_ROW)
    }

    fn bytes(&self) -> usize {
        self.node.capacity() * 4
            + self.cost.capacity() * 8
            + self.dist.capacity() * 8
            + self.last.capacity() * 4
            + 128
    }
}

/// Counters of the min-cost searches of one job (all threads).
#[derive(Default)]
pub struct CostStats {
    /// Rows asked for (a source and a bound) beyond the trajectory's own rows.
    pub lookups: AtomicU64,
    /// Of those, answered by the shared cache.
    pub hits: AtomicU64,
    /// Dijkstra searches run.
    pub searches: AtomicU64,
    /// Nodes settled by those searches.
    pub settled: AtomicU64,
    /// Times a shard of the cache was dropped to stay within its memory budget.
    pub evictions: AtomicU64,
    /// Fallback (distance) rows a trajectory asked for beyond its own.
    pub fallback_lookups: AtomicU64,
    /// Of those, answered by the shared cache (the others were searched).
    pub fallback_hits: AtomicU64,
    /// Turn-priced rows asked for ([`crate::fmm::Scoring::turn_cost_m`]).
    pub turn_lookups: AtomicU64,
    /// Turn-priced searches run (the other lookups were answered by the trajectory's rows).
    pub turn_searches: AtomicU64,
    /// Segments settled by those searches.
    pub turn_settled: AtomicU64,
    /// Network lower bounds made for the turn-priced searches (one per step that searched).
    pub turn_bounds: AtomicU64,
    /// Segments settled by their backward searches.
    pub turn_bound_settled: AtomicU64,
}

impl CostStats {
    /// `(lookups, hits, searches, settled, evictions, fallback lookups, fallback hits, turn
    /// lookups, turn searches, turn settled, turn bounds, turn bound settled)`.
    pub fn snapshot(&self) -> [u64; 12] {
        [
            self.lookups.load(Relaxed),
            self.hits.load(Relaxed),
            self.searches.load(Relaxed),
            self.settled.load(Relaxed),
            self.evictions.load(Relaxed),
            self.fallback_lookups.load(Relaxed),
            self.fallback_hits.load(Relaxed),
            self.turn_lookups.load(Relaxed),
            self.turn_searches.load(Relaxed),
            self.turn_settled.load(Relaxed),
            self.turn_bounds.load(Relaxed),
            self.turn_bound_settled.load(Relaxed),
        ]
    }
}

const SHARDS: usize = 64;

/// A row of [`CostCache`]: a min-cost row, or a distance row of the matcher's fallback search
/// (`(node, metres, last segment)` sorted by node, complete to `fallback_delta_m`).
enum Entry {
    Cost(Arc<CostRows>),
    Dist(Arc<Settled>),
}

impl Entry {
    fn bytes(&self) -> usize {
        match self {
            Entry::Cost(r) => r.bytes(),
            Entry::Dist(r) => r.capacity() * std::mem::size_of::<(u32, f64, u32)>() + 64,
        }
    }
}

/// Key of the cache: the source node, and which kind of row (one bit above the node).
fn key(source: u32, dist: bool) -> u64 {
    u64::from(source) | (u64::from(dist) << 32)
}

/// One shard of [`CostCache`]: its bytes in use and its rows by [`key`]. FxHash rather than
/// the default SipHash: the keys are node ids (no untrusted input), and the lookup runs once
/// per candidate and step.
type Shard = Mutex<(usize, HashMap<u64, Entry, FxBuildHasher>)>;

/// Rows shared by all trajectories (and threads) of a job, keyed by source node: min-cost rows
/// and the fallback search's distance rows.
///
/// A min-cost row searched further answers a smaller request exactly (see
/// [`CostDijkstra::run_until`]), so a row serves every later request it [`CostRows::answers`],
/// and a request it does not answer is searched at least as far as the row went, replacing
/// it. A distance row always runs to the same bound, so any serves. Memory stays under
/// `max_bytes`: a shard whose insert would pass its share is emptied first (the rows a
/// trajectory holds stay alive through their `Arc` until it is done). Results never depend on
/// what the cache holds.
///
/// Hand-written rather than an LRU crate: the entries are keyed by source but valid per bound,
/// and a shard-clear keeps the lock short; an LRU's recency order buys little here.
pub struct CostCache {
    shards: Vec<Shard>,
    shard_bytes: usize,
}

impl CostCache {
    pub fn new(max_bytes: usize) -> Self {
        Self {
            shards: (0..SHARDS)
                .map(|_| Mutex::new((0, HashMap::default())))
                .collect(),
            shard_bytes: max_bytes / SHARDS,
        }
    }

    fn shard(&self, source: u32) -> &Shard {
        &self.shards[(source as usize).wrapping_mul(0x9E37_79B9) % SHARDS]
    }

    /// The cached row of `source`: `Ok` when it answers the request (`found` then holds the
    /// targets' positions in it, [`CostRows::locate`]), else `Err` with how far the cached row
    /// (if any) went, for the new search to go at least as far.
    pub fn get(
        &self,
        source: u32,
        bound: f64,
        targets: &[u32],
        found: &mut Vec<u32>,
    ) -> Result<Arc<CostRows>, f64> {
        let s = self.shard(source).lock().unwrap_or_else(|e| e.into_inner());
        match s.1.get(&key(source, false)) {
            Some(Entry::Cost(r)) if r.locate(source, bound, targets, found) => Ok(r.clone()),
            Some(Entry::Cost(r)) => Err(r.bound),
            _ => Err(0.0),
        }
    }

    pub fn insert(&self, source: u32, rows: Arc<CostRows>, stats: &CostStats) {
        self.put(source, Entry::Cost(rows), stats);
    }

    /// The cached fallback (distance) row of `source`, if any.
    pub fn get_dist(&self, source: u32) -> Option<Arc<Settled>> {
        let s = self.shard(source).lock().unwrap_or_else(|e| e.into_inner());
        match s.1.get(&key(source, true)) {
            Some(Entry::Dist(r)) => Some(r.clone()),
            _ => None,
        }
    }

    pub fn insert_dist(&self, source: u32, rows: Arc<Settled>, stats: &CostStats) {
        self.put(source, Entry::Dist(rows), stats);
    }

    fn put(&self, source: u32, entry: Entry, stats: &CostStats) {
        let size = entry.bytes();
        if size > self.shard_bytes {
            return;
        }
        let k = key(source, matches!(entry, Entry::Dist(_)));
        let mut s = self.shard(source).lock().unwrap_or_else(|e| e.into_inner());
        let (used, map) = &mut *s;
        if let Some(old) = map.get(&k) {
            let keep_old = match (old, &entry) {
                (Entry::Cost(o), Entry::Cost(n)) => o.bound >= n.bound,
                _ => true, // distance rows all run to the same bound
            };
            if keep_old {
                return; // another thread was first with a row at least as large
            }
            *used -= old.bytes();
        }
        if *used + size > self.shard_bytes {
            map.clear();
            *used = 0;
            stats.evictions.fetch_add(1, Relaxed);
        }
        *used += size;
        map.insert(k, entry);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::lattice;

    #[test]
    fn costs_choose_the_cheap_route_and_track_its_length() {
        let g = lattice(3, 3, 100.0);
        // Make every segment leaving node 1 expensive: 0 -> 2 then goes around through 4.
        let w: Vec<f64> = (0..g.n_segments() as u32)
            .map(|e| if g.u()[e as usize] == 1 { 10.0 } else { 1.0 })
            .collect();
        let mut dj = CostDijkstra::new(g.n_nodes());
        let mut out = Vec::new();
        dj.run(&g, &w, 0, 1e9, &mut out);
        let r = out[out.binary_search_by_key(&2, |r| r.0).unwrap()];
        assert_eq!((r.1, r.2), (400.0, 400.0));
        dj.run(&g, &w, 0, 250.0, &mut out);
        assert!(out.iter().all(|r| r.1 <= 250.0));
        assert!(out.binary_search_by_key(&2, |r| r.0).is_err());
    }
}
