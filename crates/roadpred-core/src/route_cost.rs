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

use crate::graph::Graph;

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
        out.clear();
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
            let d = self.dist[node as usize];
            if node != source {
                out.push((node, cost, d, self.prev[node as usize]));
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
        out.sort_unstable_by_key(|r| r.0);
    }
}

/// The min-cost rows of one source node, complete for every node whose cost is `<= bound`.
pub struct CostRows {
    pub bound: f64,
    pub rows: Vec<CostRow>,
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
}

impl CostStats {
    /// `(lookups, hits, searches, settled, evictions)`.
    pub fn snapshot(&self) -> [u64; 5] {
        [
            self.lookups.load(Relaxed),
            self.hits.load(Relaxed),
            self.searches.load(Relaxed),
            self.settled.load(Relaxed),
            self.evictions.load(Relaxed),
        ]
    }
}

const SHARDS: usize = 64;

/// Min-cost rows shared by all trajectories (and threads) of a job, keyed by source node.
///
/// A row searched with a larger bound answers a smaller one exactly: Dijkstra settles nodes in
/// the same (cost, node) order whatever the bound, so every node within the smaller bound gets
/// the same cost, length and last segment. A missing row is therefore searched with the
/// requested bound rounded up to a multiple of `quantum` (at most `cap`), so that later steps
/// with slightly larger gaps reuse it. Memory stays under `max_bytes`: a shard whose insert
/// would pass its share is emptied first (the rows a trajectory holds stay alive through their
/// `Arc` until it is done). Results never depend on what the cache holds.
///
/// Hand-written rather than an LRU crate: the entries are keyed by source but valid per bound,
/// and a shard-clear keeps the lock short; an LRU's recency order buys little here.
pub struct CostCache {
    shards: Vec<Mutex<(usize, HashMap<u32, Arc<CostRows>>)>>,
    shard_bytes: usize,
    quantum: f64,
    cap: f64,
}

impl CostCache {
    pub fn new(max_bytes: usize, quantum: f64, cap: f64) -> Self {
        Self {
            shards: (0..SHARDS)
                .map(|_| Mutex::new((0, HashMap::new())))
                .collect(),
            shard_bytes: max_bytes / SHARDS,
            quantum,
            cap,
        }
    }

    fn shard(&self, source: u32) -> &Mutex<(usize, HashMap<u32, Arc<CostRows>>)> {
        &self.shards[(source as usize).wrapping_mul(0x9E37_79B9) % SHARDS]
    }

    /// The bound a missing row is searched with when `bound` is asked for.
    pub fn search_bound(&self, bound: f64) -> f64 {
        if self.quantum > 0.0 {
            ((bound / self.quantum).ceil() * self.quantum)
                .min(self.cap)
                .max(bound)
        } else {
            bound
        }
    }

    pub fn get(&self, source: u32, bound: f64) -> Option<Arc<CostRows>> {
        let s = self.shard(source).lock().unwrap_or_else(|e| e.into_inner());
        s.1.get(&source).filter(|r| r.bound >= bound).cloned()
    }

    pub fn insert(&self, source: u32, rows: Arc<CostRows>, stats: &CostStats) {
        let size = rows_bytes(&rows);
        if size > self.shard_bytes {
            return;
        }
        let mut s = self.shard(source).lock().unwrap_or_else(|e| e.into_inner());
        let (used, map) = &mut *s;
        if let Some(old) = map.get(&source) {
            if old.bound >= rows.bound {
                return; // another thread was first with a row at least as large
            }
            *used -= rows_bytes(old);
        }
        if *used + size > self.shard_bytes {
            map.clear();
            *used = 0;
            stats.evictions.fetch_add(1, Relaxed);
        }
        *used += size;
        map.insert(source, rows);
    }
}

fn rows_bytes(r: &CostRows) -> usize {
    r.rows.capacity() * std::mem::size_of::<CostRow>() + 64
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
