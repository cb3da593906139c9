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

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

use crate::graph::Graph;

/// One settled segment: `(segment, cost to its start (turn into it included), distance in
/// metres to its start, the segment before it)`, sorted by segment.
pub type TurnRow = (u32, f64, f64, u32);

/// The settled segments of one search: every segment whose route costs at most `reach` when
/// the search ran to its bound (`complete`), less than `reach` when it stopped at its targets.
#[derive(Debug, Clone, Default)]
pub struct TurnRows {
    pub reach: f64,
    pub complete: bool,
    pub rows: Vec<TurnRow>,
}

impl TurnRows {
    /// True when this row gives the same answer as a search to `bound` for each of `targets`.
    pub fn answers(&self, bound: f64, targets: &[u32]) -> bool {
        bound < self.reach
            || (self.complete && bound <= self.reach)
            || targets.iter().all(|&t| self.get(t).is_some())
    }

    /// The entry of segment `e`, if settled.
    pub fn get(&self, e: u32) -> Option<&TurnRow> {
        self.rows
            .binary_search_by_key(&e, |r| r.0)
            .ok()
            .map(|i| &self.rows[i])
    }

    /// Append the segments strictly between `source` and `target` (in driving order);
    /// `false`, appending nothing, when `target` is not settled.
    pub fn path(&self, source: u32, target: u32, out: &mut Vec<u32>) -> bool {
        let start = out.len();
        let mut cur = target;
        for _ in 0..=self.rows.len() {
            let Some(&(_, _, _, prev)) = self.get(cur) else {
                break;
            };
            if prev == source {
                out[start..].reverse();
                return true;
            }
            out.push(prev);
            cur = prev;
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

#[derive(Clone, Copy, PartialEq)]
struct Item {
    cost: f64,
    seg: u32,
}
impl Eq for Item {}
impl Ord for Item {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on cost, ties by segment index (deterministic settling order).
        other
            .cost
            .total_cmp(&self.cost)
            .then_with(|| other.seg.cmp(&self.seg))
    }
}
impl PartialOrd for Item {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Every segment whose turn-priced route from the end of `source` costs at most `bound`
/// (`cost_per_m[e]` per metre of segment `e`, 1 when `None`; `turn_cost_m` per radian), or
/// fewer: the search stops once every one of `targets` is settled (an empty list: at the
/// bound). The source itself is settled only when a loop leads back to it. Settling runs in
/// (cost, segment) order, so a search that stops earlier gives the same entries, routes
/// included, for what it settled.
pub fn search(
    g: &Graph,
    cost_per_m: Option<&[f64]>,
    turn_cost_m: f64,
    source: u32,
    bound: f64,
    targets: &[u32],
) -> TurnRows {
    let mut left: Vec<u32> = targets.to_vec();
    left.sort_unstable();
    left.dedup();
    let mut n_left = left.len();
    let lengths = g.length_m();
    let mut best: HashMap<u32, (f64, f64, u32, bool)> = HashMap::new();
    let mut heap = BinaryHeap::new();
    let mut settled: Vec<TurnRow> = Vec::new();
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
                heap.push(Item { cost: c, seg: f });
            }
        }
        let next = loop {
            match heap.pop() {
                None => break None,
                Some(Item { cost, seg }) => {
                    let e = best.get_mut(&seg).expect("pushed segments have a label");
                    if e.3 || cost > e.0 {
                        continue;
                    }
                    e.3 = true;
                    break Some((seg, *e));
                }
            }
        };
        let Some((seg, (c, d, prev, _))) = next else {
            break;
        };
        settled.push((seg, c, d, prev));
        if n_left > 0 && left.binary_search(&seg).is_ok() {
            n_left -= 1;
            if n_left == 0 {
                settled.sort_unstable_by_key(|r| r.0);
                return TurnRows {
                    reach: c,
                    complete: false,
                    rows: settled,
                };
            }
        }
        let len = lengths[seg as usize];
        let w = cost_per_m.map_or(1.0, |cw| cw[seg as usize]);
        (from, base, dist) = (seg, c + len * w, d + len);
    }
    settled.sort_unstable_by_key(|r| r.0);
    TurnRows {
        reach: bound,
        complete: true,
        rows: settled,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::lattice;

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
}
