//! Nearest-segment queries over the polylines of a [`Graph`].
//!
//! Each straight piece of every segment polyline goes into an R-tree (`rstar`); a query walks
//! the pieces in increasing distance and keeps the first (closest) piece of each segment, so
//! the k nearest *segments* within a radius_m come out exactly, in order of distance.

use rstar::primitives::{GeomWithData, Line};
use rstar::RTree;

use crate::graph::Graph;

type Piece = GeomWithData<Line<[f64; 2]>, (u32, u32)>;

/// A segment near a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Dense index of the segment.
    pub edge: u32,
    /// Euclidean distance from the query point to the segment polyline.
    pub dist: f64,
    /// Position of the projected point along the segment, from its start, in the units of
    /// `length_m` (the polyline length is rescaled to `length_m`).
    pub offset: f64,
    /// The projected point on the polyline.
    pub point: [f64; 2],
}

/// An R-tree over the straight pieces of every segment, with cumulative piece lengths.
pub struct SegmentIndex {
    tree: RTree<Piece>,
    /// Cumulative planar length at the start of each vertex, per `Graph` vertex slot.
    cum: Vec<f64>,
    /// Planar length of each whole segment polyline.
    planar_len: Vec<f64>,
}

fn project(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> (f64, [f64; 2]) {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (t, [a[0] + t * dx, a[1] + t * dy])
}

impl SegmentIndex {
    /// Bulk-load the index from a graph.
    pub fn new(g: &Graph) -> Self {
        let mut pieces = Vec::new();
        let mut cum = Vec::new();
        let mut planar_len = Vec::with_capacity(g.n_segments());
        for e in 0..g.n_segments() as u32 {
            let pts = g.geometry(e);
            let mut acc = 0.0;
            cum.push(0.0);
            for (i, w) in pts.windows(2).enumerate() {
                acc += ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
                cum.push(acc);
                pieces.push(Piece::new(Line::new(w[0], w[1]), (e, i as u32)));
            }
            planar_len.push(acc);
        }
        Self {
            tree: RTree::bulk_load(pieces),
            cum,
            planar_len,
        }
    }

    /// The planar length of segment `e`'s polyline (before rescaling to `length_m`).
    pub fn planar_length(&self, e: u32) -> f64 {
        self.planar_len[e as usize]
    }

    /// Project `p` onto segment `e` (any segment, near or not).
    pub fn project_onto(&self, g: &Graph, e: u32, p: [f64; 2]) -> Candidate {
        let pts = g.geometry(e);
        let mut best: Option<Candidate> = None;
        for i in 0..pts.len() - 1 {
            let c = self.candidate(g, e, i as u32, p);
            if best.is_none_or(|b| c.dist < b.dist) {
                best = Some(c);
            }
        }
        best.expect("a segment has at least one piece")
    }

    fn candidate(&self, g: &Graph, e: u32, piece: u32, p: [f64; 2]) -> Candidate {
        let pts = g.geometry(e);
        let (a, b) = (pts[piece as usize], pts[piece as usize + 1]);
        let (t, q) = project(p, a, b);
        let base = self.vertex_slot(g, e) + piece as usize;
        let along = self.cum[base] + t * (self.cum[base + 1] - self.cum[base]);
        let planar = self.planar_len[e as usize];
        let len = g.length_m()[e as usize];
        let offset = if planar > 0.0 {
            (along / planar * len).clamp(0.0, len)
        } else {
            0.0
        };
        Candidate {
            edge: e,
            dist: ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt(),
            offset,
            point: q,
        }
    }

    fn vertex_slot(&self, g: &Graph, e: u32) -> usize {
        // `cum` is laid out exactly like the graph's vertex array.
        g.geometry_offset(e)
    }

    /// The `k` nearest segments to `p` whose distance is at most `radius_m`, nearest first.
    /// Ties are broken by segment index, so results are deterministic.
    pub fn nearest(&self, g: &Graph, p: [f64; 2], k: usize, radius_m: f64) -> Vec<Candidate> {
        let mut out: Vec<Candidate> = Vec::with_capacity(k);
        if k == 0 || !p[0].is_finite() || !p[1].is_finite() || radius_m.is_nan() || radius_m < 0.0 {
            return out;
        }
        let r2 = radius_m * radius_m;
        let mut kth_d2 = f64::INFINITY;
        for (piece, d2) in self.tree.nearest_neighbor_iter_with_distance_2(&p) {
            if d2 > r2 || d2 > kth_d2 {
                break;
            }
            let (e, i) = piece.data;
            if out.iter().any(|c| c.edge == e) {
                continue;
            }
            out.push(self.candidate(g, e, i, p));
            if out.len() == k {
                // Keep walking only through pieces tied with the k-th distance.
                kth_d2 = d2;
            }
        }
        out.sort_by(|a, b| a.dist.total_cmp(&b.dist).then(a.edge.cmp(&b.edge)));
        out.truncate(k);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Graph {
        // A 4x4 lattice of 10 m blocks with two-way streets.
        crate::testutil::lattice(4, 4, 10.0)
    }

    fn brute(g: &Graph, idx: &SegmentIndex, p: [f64; 2], k: usize, r: f64) -> Vec<(u32, f64)> {
        let mut all: Vec<Candidate> = (0..g.n_segments() as u32)
            .map(|e| idx.project_onto(g, e, p))
            .filter(|c| c.dist <= r)
            .collect();
        all.sort_by(|a, b| a.dist.total_cmp(&b.dist).then(a.edge.cmp(&b.edge)));
        all.truncate(k);
        all.iter().map(|c| (c.edge, c.dist)).collect()
    }

    #[test]
    fn nearest_equals_brute_force() {
        let g = grid();
        let idx = SegmentIndex::new(&g);
        let mut s = 12345u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 10_000) as f64 / 10_000.0
        };
        for _ in 0..500 {
            let p = [rnd() * 40.0 - 5.0, rnd() * 40.0 - 5.0];
            let k = 1 + (rnd() * 8.0) as usize;
            let r = rnd() * 12.0;
            let got: Vec<(u32, f64)> = idx
                .nearest(&g, p, k, r)
                .iter()
                .map(|c| (c.edge, c.dist))
                .collect();
            assert_eq!(got, brute(&g, &idx, p, k, r), "p={p:?} k={k} r={r}");
        }
    }

    #[test]
    fn offset_is_along_segment() {
        let g = grid();
        let idx = SegmentIndex::new(&g);
        // Segment 0 runs (0,0) -> (10,0).
        let c = idx.project_onto(&g, 0, [3.0, 2.0]);
        assert!((c.offset - 3.0).abs() < 1e-12);
        assert!((c.dist - 2.0).abs() < 1e-12);
        // Segment 1 is its reverse.
        let c = idx.project_onto(&g, 1, [3.0, 2.0]);
        assert!((c.offset - 7.0).abs() < 1e-12);
    }
}
