//! The directed road-segment graph.
//!
//! Segments (directed edges between intersections) are the nodes of the prediction problem;
//! segment `b` is a successor of segment `a` when `v(a) == u(b)`. Successor and predecessor
//! lists are stored in CSR form (`offsets[i]..offsets[i + 1]` indexes `targets`), sorted by
//! segment index so that results are deterministic.
//!
//! All coordinates here are in a metric, planar CRS (the Python side projects lon/lat to UTM
//! before building the graph); lengths are metres (or the network's own unit when planar).

use std::sync::OnceLock;

use crate::error::{Error, ErrorKind, Result};
use crate::turn_route::TurnTables;

/// Everything needed to build a [`Graph`]; indices are dense (`0..n`).
#[derive(Debug, Clone, Default)]
pub struct GraphInput {
    /// Number of intersections (graph vertices).
    pub n_nodes: u32,
    /// Start node of each segment.
    pub u: Vec<u32>,
    /// End node of each segment.
    pub v: Vec<u32>,
    /// Length of each segment (metres).
    pub length_m: Vec<f64>,
    /// Polyline of segment `i` is `xy[geom_offsets[i]..geom_offsets[i + 1]]`; at least 2 points.
    pub geom_offsets: Vec<u32>,
    /// Polyline vertices, metric coordinates.
    pub xy: Vec<[f64; 2]>,
    /// Leave out `b` from the successors of `a` when `b` is `a` driven backwards
    /// (`u(b) == v(a)` and `v(b) == u(a)`).
    pub drop_uturns: bool,
}

/// An immutable directed road-segment graph with CSR successor and predecessor lists.
#[derive(Debug, Clone)]
pub struct Graph {
    n_nodes: u32,
    u: Vec<u32>,
    v: Vec<u32>,
    length_m: Vec<f64>,
    geom_offsets: Vec<u32>,
    xy: Vec<[f64; 2]>,
    succ_offsets: Vec<u32>,
    succ: Vec<u32>,
    pred_offsets: Vec<u32>,
    pred: Vec<u32>,
    node_out_offsets: Vec<u32>,
    node_out: Vec<u32>,
    node_in_offsets: Vec<u32>,
    node_in: Vec<u32>,
    /// What the turn-priced search needs, made on its first use.
    turn: OnceLock<TurnTables>,
}

fn csr(n_rows: usize, rows: &[u32], cols: &[u32]) -> (Vec<u32>, Vec<u32>) {
    let mut offsets = vec![0u32; n_rows + 1];
    for &r in rows {
        offsets[r as usize + 1] += 1;
    }
    for i in 0..n_rows {
        offsets[i + 1] += offsets[i];
    }
    let mut fill = offsets.clone();
    let mut targets = vec![0u32; cols.len()];
    for (&r, &c) in rows.iter().zip(cols) {
        let slot = &mut fill[r as usize];
        targets[*slot as usize] = c;
        *slot += 1;
    }
    for i in 0..n_rows {
        targets[offsets[i] as usize..offsets[i + 1] as usize].sort_unstable();
    }
    (offsets, targets)
}

impl Graph {
    /// Validate the input and build the CSR lists.
    pub fn new(input: GraphInput) -> Result<Self> {
        let n = input.u.len();
        if input.v.len() != n || input.length_m.len() != n {
            return Err(Error::new(
                ErrorKind::InvalidInput,
                format!(
                    "u, v and length_m must have one entry per segment (got {}, {}, {})",
                    n,
                    input.v.len(),
                    input.length_m.len()
                ),
            ));
        }
        if n >= u32::MAX as usize {
            return Err(Error::new(ErrorKind::InvalidInput, "too many segments"));
        }
        if input.geom_offsets.len() != n + 1 {
            return Err(Error::new(
                ErrorKind::InvalidInput,
                format!(
                    "geom_offsets must have n_segments + 1 = {} entries (got {})",
                    n + 1,
                    input.geom_offsets.len()
                ),
            ));
        }
        if input.geom_offsets.first().copied().unwrap_or(0) != 0
            || *input.geom_offsets.last().unwrap_or(&0) as usize != input.xy.len()
        {
            return Err(Error::new(
                ErrorKind::InvalidInput,
                "geom_offsets must start at 0 and end at the number of vertices",
            ));
        }
        for i in 0..n {
            let (a, b) = (input.geom_offsets[i], input.geom_offsets[i + 1]);
            if b < a + 2 {
                return Err(Error::new(
                    ErrorKind::InvalidInput,
                    format!("segment {i}: geometry needs at least 2 vertices"),
                ));
            }
            let (uu, vv) = (input.u[i], input.v[i]);
            if uu >= input.n_nodes || vv >= input.n_nodes {
                return Err(Error::new(
                    ErrorKind::IndexOutOfRange,
                    format!(
                        "segment {i}: node index ({uu}, {vv}) out of range for {} nodes",
                        input.n_nodes
                    ),
                ));
            }
            let len = input.length_m[i];
            if !len.is_finite() || len < 0.0 {
                return Err(Error::new(
                    ErrorKind::InvalidValue,
                    format!("segment {i}: length_m = {len} is not a finite non-negative number"),
                ));
            }
        }
        if let Some(p) = input
            .xy
            .iter()
            .position(|p| !p[0].is_finite() || !p[1].is_finite())
        {
            return Err(Error::new(
                ErrorKind::InvalidValue,
                format!("vertex {p}: coordinates are not finite"),
            ));
        }

        let nn = input.n_nodes as usize;
        let seg_ids: Vec<u32> = (0..n as u32).collect();
        // Segments leaving each node, then successor pairs (a, b) with v(a) == u(b).
        let (node_out_offsets, node_out) = csr(nn, &input.u, &seg_ids);
        let (node_in_offsets, node_in) = csr(nn, &input.v, &seg_ids);
        let mut rows = Vec::new();
        let mut cols = Vec::new();
        for a in 0..n {
            let end = input.v[a] as usize;
            for &b in &node_out[node_out_offsets[end] as usize..node_out_offsets[end + 1] as usize]
            {
                let is_uturn = input.v[b as usize] == input.u[a];
                if input.drop_uturns && is_uturn {
                    continue;
                }
                rows.push(a as u32);
                cols.push(b);
            }
        }
        let (succ_offsets, succ) = csr(n, &rows, &cols);
        let (pred_offsets, pred) = csr(n, &cols, &rows);
        Ok(Self {
            n_nodes: input.n_nodes,
            u: input.u,
            v: input.v,
            length_m: input.length_m,
            geom_offsets: input.geom_offsets,
            xy: input.xy,
            succ_offsets,
            succ,
            pred_offsets,
            pred,
            node_out_offsets,
            node_out,
            node_in_offsets,
            node_in,
            turn: OnceLock::new(),
        })
    }

    pub fn n_segments(&self) -> usize {
        self.u.len()
    }
    pub fn n_nodes(&self) -> usize {
        self.n_nodes as usize
    }
    pub fn u(&self) -> &[u32] {
        &self.u
    }
    pub fn v(&self) -> &[u32] {
        &self.v
    }
    pub fn length_m(&self) -> &[f64] {
        &self.length_m
    }
    /// Successor segments of segment `e`, sorted.
    pub fn successors(&self, e: u32) -> &[u32] {
        let e = e as usize;
        &self.succ[self.succ_offsets[e] as usize..self.succ_offsets[e + 1] as usize]
    }
    /// Predecessor segments of segment `e`, sorted.
    pub fn predecessors(&self, e: u32) -> &[u32] {
        let e = e as usize;
        &self.pred[self.pred_offsets[e] as usize..self.pred_offsets[e + 1] as usize]
    }
    /// Segments that start at node `n`, sorted.
    pub fn out_segments(&self, n: u32) -> &[u32] {
        let n = n as usize;
        &self.node_out[self.node_out_offsets[n] as usize..self.node_out_offsets[n + 1] as usize]
    }
    /// Segments that end at node `n`, sorted.
    pub fn in_segments(&self, n: u32) -> &[u32] {
        let n = n as usize;
        &self.node_in[self.node_in_offsets[n] as usize..self.node_in_offsets[n + 1] as usize]
    }
    /// The largest number of segments ending at one node.
    pub fn max_in_degree(&self) -> usize {
        self.node_in_offsets
            .windows(2)
            .map(|w| (w[1] - w[0]) as usize)
            .max()
            .unwrap_or(0)
    }
    /// The polyline of segment `e` (metric coordinates).
    pub fn geometry(&self, e: u32) -> &[[f64; 2]] {
        let e = e as usize;
        &self.xy[self.geom_offsets[e] as usize..self.geom_offsets[e + 1] as usize]
    }
    /// Index of segment `e`'s first vertex in the flat vertex array.
    pub fn geometry_offset(&self, e: u32) -> usize {
        self.geom_offsets[e as usize] as usize
    }
    /// The turn angles and lower-bound scale of [`crate::turn_route`], made once per graph.
    pub fn turn_tables(&self) -> &TurnTables {
        self.turn.get_or_init(|| TurnTables::new(self))
    }
    pub fn succ_csr(&self) -> (&[u32], &[u32]) {
        (&self.succ_offsets, &self.succ)
    }
    pub fn pred_csr(&self) -> (&[u32], &[u32]) {
        (&self.pred_offsets, &self.pred)
    }
    /// Is `b` a successor of `a`?
    pub fn is_successor(&self, a: u32, b: u32) -> bool {
        self.successors(a).binary_search(&b).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(u: &[u32], v: &[u32], pts: &[[f64; 2]]) -> GraphInput {
        let n = u.len();
        let mut xy = Vec::new();
        let mut off = vec![0u32];
        let mut len = Vec::new();
        for i in 0..n {
            let a = pts[u[i] as usize];
            let b = pts[v[i] as usize];
            xy.push(a);
            xy.push(b);
            off.push(xy.len() as u32);
            len.push(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt());
        }
        GraphInput {
            n_nodes: pts.len() as u32,
            u: u.to_vec(),
            v: v.to_vec(),
            length_m: len,
            geom_offsets: off,
            xy,
            drop_uturns: false,
        }
    }

    #[test]
    fn successors_and_uturns() {
        // 0 <-> 1 -> 2
        let pts = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]];
        let mut inp = line(&[0, 1, 1], &[1, 0, 2], &pts);
        let g = Graph::new(inp.clone()).unwrap();
        assert_eq!(g.successors(0), &[1, 2]);
        assert_eq!(g.successors(1), &[0]);
        assert_eq!(g.successors(2), &[] as &[u32]);
        assert_eq!(g.predecessors(2), &[0]);
        assert!(g.is_successor(0, 2));
        inp.drop_uturns = true;
        let g = Graph::new(inp).unwrap();
        assert_eq!(g.successors(0), &[2]);
        assert_eq!(g.successors(1), &[] as &[u32]);
    }

    #[test]
    fn rejects_bad_input() {
        let pts = [[0.0, 0.0], [1.0, 0.0]];
        let mut inp = line(&[0], &[1], &pts);
        inp.u[0] = 7;
        let e = Graph::new(inp).unwrap_err();
        assert_eq!(e.kind, ErrorKind::IndexOutOfRange);
        let mut inp = line(&[0], &[1], &pts);
        inp.length_m[0] = f64::NAN;
        assert_eq!(Graph::new(inp).unwrap_err().kind, ErrorKind::InvalidValue);
        let mut inp = line(&[0], &[1], &pts);
        inp.geom_offsets = vec![0, 1];
        assert_eq!(Graph::new(inp).unwrap_err().kind, ErrorKind::InvalidInput);
    }
}
