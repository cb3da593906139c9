//! The Upper-Bounded Origin-Destination Table (UBODT) of Fast Map Matching.
//!
//! For every intersection `s` a bounded Dijkstra over the directed segments keeps each node
//! `t` whose network distance from `s` is at most `delta_m`, with that distance and the last
//! segment of the shortest path (`prev_edge`). Rows are grouped by source in CSR form and sorted
//! by target, so a lookup is a binary search inside one source's block: its cost depends on the
//! size of that block only, not on a hash function tuned for large networks (FMM's hash uses a
//! fixed multiplier of 50,000 and degrades on small dense networks).
//!
//! The columns are stored apart (struct of arrays): a lookup touches only the `key` column
//! until it finds its row. One row takes 12 bytes (`u32` key, `f32` distance, `u32` edge);
//! FMM's record takes 28 bytes plus its hash-chain pointer. A row's key is not the target's
//! node index but its rank in a Morton (Z-order) sort of the node coordinates: the targets
//! looked up together (the candidates of one GPS point) are near each other, so their binary
//! searches end in the same few cache lines of the row (about 10 % faster matching).
//!
//! Paths are rebuilt through `prev_edge` links inside the source's own block: those links form
//! the shortest-path tree of that source's Dijkstra, so the walk always ends at the source (FMM
//! walks `next_n` links through other sources' rows, which can cycle on ties of zero-length
//! edges).
//!
//! ```
//! use roadpred_core::graph::{Graph, GraphInput};
//! use roadpred_core::ubodt::Ubodt;
//! // 0 -> 1 -> 2, 10 m each.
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
//! let ub = Ubodt::build(&g, 15.0, "toy").unwrap();
//! assert_eq!(ub.get(0, 1).unwrap().dist, 10.0);
//! assert!(ub.get(0, 2).is_none()); // 20 m > delta_m
//! let mut path = Vec::new();
//! assert!(ub.path(&g, 1, 2, &mut path));
//! assert_eq!(path, vec![1]);
//! ```

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;

use rayon::prelude::*;

use crate::error::{Error, ErrorKind, Result};
use crate::graph::Graph;

/// File magic of a saved UBODT.
pub const MAGIC: &[u8; 8] = b"RPUBODT\0";
/// Version of the file layout written by [`Ubodt::save`].
pub const VERSION: u32 = 1;

/// One UBODT row as returned by [`Ubodt::get`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// Network distance from the source node to the target node.
    pub dist: f64,
    /// The last segment of the shortest path (it ends at the target node).
    pub prev_edge: u32,
}

/// The table: rows of source `s` are `offsets[s]..offsets[s + 1]`, sorted by `key`
/// (`key = rank[target]`).
#[derive(Debug, Clone)]
pub struct Ubodt {
    delta_m: f64,
    fingerprint: String,
    n_nodes: u32,
    n_segments: u32,
    offsets: Vec<u64>,
    rank: Vec<u32>,
    key: Vec<u32>,
    dist: Vec<f32>,
    prev_edge: Vec<u32>,
}

/// Rank of every node in a Morton (Z-order) sort of node coordinates (ties by index).
pub fn morton_rank(g: &Graph) -> Vec<u32> {
    let n = g.n_nodes();
    let mut xy = vec![[f64::NAN; 2]; n];
    for e in 0..g.n_segments() as u32 {
        let pts = g.geometry(e);
        xy[g.u()[e as usize] as usize] = pts[0];
        xy[g.v()[e as usize] as usize] = pts[pts.len() - 1];
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in xy.iter().filter(|p| p[0].is_finite()) {
        for d in 0..2 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let spread = |v: u64| {
        let mut v = v & 0xFFFF;
        v = (v | (v << 8)) & 0x00FF_00FF;
        v = (v | (v << 4)) & 0x0F0F_0F0F;
        v = (v | (v << 2)) & 0x3333_3333;
        (v | (v << 1)) & 0x5555_5555
    };
    let q = |d: usize, x: f64| {
        let w = hi[d] - lo[d];
        if x.is_finite() && w > 0.0 {
            ((x - lo[d]) / w * 65535.0) as u64
        } else {
            0
        }
    };
    let mut order: Vec<(u64, u32)> = xy
        .iter()
        .enumerate()
        .map(|(i, p)| (spread(q(0, p[0])) | (spread(q(1, p[1])) << 1), i as u32))
        .collect();
    order.sort_unstable();
    let mut rank = vec![0u32; n];
    for (r, &(_, i)) in order.iter().enumerate() {
        rank[i as usize] = r as u32;
    }
    rank
}

#[derive(Clone, Copy, PartialEq)]
struct HeapItem {
    dist: f64,
    node: u32,
}
impl Eq for HeapItem {}
impl Ord for HeapItem {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on distance, ties by node index (deterministic settling order).
        other
            .dist
            .total_cmp(&self.dist)
            .then_with(|| other.node.cmp(&self.node))
    }
}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Reusable state of a bounded Dijkstra over intersections (one per thread).
pub struct Dijkstra {
    dist: Vec<f64>,
    prev: Vec<u32>,
    touched: Vec<u32>,
    heap: BinaryHeap<HeapItem>,
}

/// What a bounded Dijkstra settled: `(node, dist, prev_edge)` in settling order, source excluded.
pub type Settled = Vec<(u32, f64, u32)>;

impl Dijkstra {
    pub fn new(n_nodes: usize) -> Self {
        Self {
            dist: vec![f64::INFINITY; n_nodes],
            prev: vec![u32::MAX; n_nodes],
            touched: Vec::new(),
            heap: BinaryHeap::new(),
        }
    }

    /// All nodes within `delta_m` of `source` (source excluded), in settling order.
    pub fn run(&mut self, g: &Graph, source: u32, delta_m: f64, out: &mut Settled) {
        out.clear();
        let lengths = g.length_m();
        let vs = g.v();
        self.dist[source as usize] = 0.0;
        self.touched.push(source);
        self.heap.push(HeapItem {
            dist: 0.0,
            node: source,
        });
        while let Some(HeapItem { dist, node }) = self.heap.pop() {
            if dist > self.dist[node as usize] {
                continue; // stale entry
            }
            if node != source {
                out.push((node, dist, self.prev[node as usize]));
            }
            for &e in g.out_segments(node) {
                let nd = dist + lengths[e as usize];
                let w = vs[e as usize] as usize;
                if nd <= delta_m && nd < self.dist[w] {
                    if self.dist[w].is_infinite() {
                        self.touched.push(w as u32);
                    }
                    self.dist[w] = nd;
                    self.prev[w] = e;
                    self.heap.push(HeapItem {
                        dist: nd,
                        node: w as u32,
                    });
                }
            }
        }
        for &t in &self.touched {
            self.dist[t as usize] = f64::INFINITY;
            self.prev[t as usize] = u32::MAX;
        }
        self.touched.clear();
    }
}

/// Sources per parallel batch: bounds the extra memory held while rows are gathered.
const BATCH: usize = 512;

impl Ubodt {
    /// Run a bounded Dijkstra (up to `delta_m`) from every node, in parallel over sources on the
    /// current rayon pool. The result does not depend on the number of threads.
    pub fn build(g: &Graph, delta_m: f64, fingerprint: &str) -> Result<Self> {
        if !(delta_m.is_finite() && delta_m >= 0.0) {
            return Err(Error::new(
                ErrorKind::InvalidValue,
                format!("delta_m = {delta_m} must be a finite non-negative distance"),
            ));
        }
        let n = g.n_nodes();
        let rank = morton_rank(g);
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0u64);
        let (mut key, mut dist, mut prev_edge) = (Vec::new(), Vec::new(), Vec::new());
        let sources: Vec<u32> = (0..n as u32).collect();
        for batch in sources.chunks(BATCH) {
            let rows: Vec<Vec<(u32, f32, u32)>> = batch
                .par_iter()
                .map_init(
                    || (Dijkstra::new(n), Settled::new()),
                    |(dj, settled), &s| {
                        dj.run(g, s, delta_m, settled);
                        let mut row: Vec<(u32, f32, u32)> = settled
                            .iter()
                            .map(|&(t, d, e)| (rank[t as usize], d as f32, e))
                            .collect();
                        row.sort_unstable_by_key(|r| r.0);
                        row
                    },
                )
                .collect();
            // Exact growth: a large buffer is then resized in place (mremap) instead of being
            // doubled, so the table never holds much more memory than its rows.
            let add: usize = rows.iter().map(Vec::len).sum();
            key.reserve_exact(add);
            dist.reserve_exact(add);
            prev_edge.reserve_exact(add);
            for row in rows {
                for (t, d, e) in row {
                    key.push(t);
                    dist.push(d);
                    prev_edge.push(e);
                }
                offsets.push(key.len() as u64);
            }
        }
        Ok(Self {
            delta_m,
            fingerprint: fingerprint.to_owned(),
            n_nodes: n as u32,
            n_segments: g.n_segments() as u32,
            offsets,
            rank,
            key,
            dist,
            prev_edge,
        })
    }

    pub fn delta_m(&self) -> f64 {
        self.delta_m
    }
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }
    pub fn n_nodes(&self) -> usize {
        self.n_nodes as usize
    }
    /// Number of rows (source-target pairs within `delta_m`).
    pub fn n_rows(&self) -> usize {
        self.key.len()
    }
    /// Bytes held by the table's columns.
    pub fn memory_bytes(&self) -> usize {
        self.offsets.len() * 8 + self.rank.len() * 4 + self.key.len() * 12
    }

    /// Does this table belong to `g` (same node and segment counts)?
    pub fn fits(&self, g: &Graph) -> bool {
        self.n_nodes as usize == g.n_nodes() && self.n_segments as usize == g.n_segments()
    }

    /// The row `source -> target`, or `None` when the target is farther than `delta_m`
    /// (or either index is out of range). `get(s, s)` is `None`: a node's distance to itself
    /// is 0 and needs no table.
    #[inline]
    pub fn get(&self, source: u32, target: u32) -> Option<Record> {
        if source >= self.n_nodes {
            return None;
        }
        let (a, b) = (
            self.offsets[source as usize] as usize,
            self.offsets[source as usize + 1] as usize,
        );
        let k = *self.rank.get(target as usize)?;
        let i = a + self.key[a..b].binary_search(&k).ok()?;
        Some(Record {
            dist: self.dist[i] as f64,
            prev_edge: self.prev_edge[i],
        })
    }

    /// The search key of node `n` in every row (see the module docs).
    #[inline]
    pub fn key_of(&self, n: u32) -> u32 {
        self.rank[n as usize]
    }

    /// The rows of one source: `(keys, dists, prev_edges)`, sorted by key.
    pub fn row(&self, source: u32) -> (&[u32], &[f32], &[u32]) {
        let (a, b) = (
            self.offsets[source as usize] as usize,
            self.offsets[source as usize + 1] as usize,
        );
        (&self.key[a..b], &self.dist[a..b], &self.prev_edge[a..b])
    }

    /// Append to `out` the segments of the shortest path from node `source` to node `target`
    /// (nothing when they are equal). Returns `false`, leaving `out` unchanged, when the pair is
    /// not in the table.
    pub fn path(&self, g: &Graph, source: u32, target: u32, out: &mut Vec<u32>) -> bool {
        if source == target {
            return true;
        }
        if source >= self.n_nodes {
            return false;
        }
        let start = out.len();
        let us = g.u();
        let mut cur = target;
        // A tree walk visits each row at most once; the bound only guards a corrupt table.
        let limit = self.row(source).0.len() + 1;
        for _ in 0..limit {
            let Some(r) = self.get(source, cur) else {
                out.truncate(start);
                return false;
            };
            out.push(r.prev_edge);
            cur = us[r.prev_edge as usize];
            if cur == source {
                out[start..].reverse();
                return true;
            }
        }
        out.truncate(start);
        false
    }

    /// Write the table to `path` (the caller makes it atomic by writing to a temporary path).
    pub fn save(&self, path: &Path) -> Result<()> {
        let ctx = |e: std::io::Error| {
            Error::new(
                ErrorKind::Io,
                format!("cannot write UBODT {}: {e}", path.display()),
            )
        };
        let mut w = Hashed::new(BufWriter::new(File::create(path).map_err(ctx)?));
        w.put(MAGIC).map_err(ctx)?;
        w.put(&VERSION.to_le_bytes()).map_err(ctx)?;
        w.put(&(self.fingerprint.len() as u32).to_le_bytes())
            .map_err(ctx)?;
        w.put(self.fingerprint.as_bytes()).map_err(ctx)?;
        w.put(&self.delta_m.to_le_bytes()).map_err(ctx)?;
        w.put(&(self.n_nodes as u64).to_le_bytes()).map_err(ctx)?;
        w.put(&(self.n_segments as u64).to_le_bytes())
            .map_err(ctx)?;
        w.put(&(self.key.len() as u64).to_le_bytes()).map_err(ctx)?;
        write_col(&mut w, &self.offsets, |x| x.to_le_bytes()).map_err(ctx)?;
        write_col(&mut w, &self.rank, |x| x.to_le_bytes()).map_err(ctx)?;
        write_col(&mut w, &self.key, |x| x.to_le_bytes()).map_err(ctx)?;
        write_col(&mut w, &self.dist, |x| x.to_le_bytes()).map_err(ctx)?;
        write_col(&mut w, &self.prev_edge, |x| x.to_le_bytes()).map_err(ctx)?;
        let h = w.hash;
        let mut inner = w.inner;
        inner.write_all(&h.to_le_bytes()).map_err(ctx)?;
        inner.flush().map_err(ctx)?;
        Ok(())
    }

    /// Read a table written by [`Ubodt::save`] and check it against `g` and, when given, the
    /// expected network fingerprint and delta_m. A truncated, corrupt or foreign file is an error.
    pub fn load(
        path: &Path,
        g: &Graph,
        fingerprint: Option<&str>,
        delta_m: Option<f64>,
    ) -> Result<Self> {
        let p = path.display().to_string();
        let file = File::open(path)
            .map_err(|e| Error::new(ErrorKind::Io, format!("cannot open UBODT {p}: {e}")))?;
        let file_len = file.metadata().map(|m| m.len()).unwrap_or(u64::MAX);
        let mut r = Hashed::new(BufReader::new(file));
        let fmt = |what: &str| {
            Error::new(
                ErrorKind::Format,
                format!("UBODT {p}: {what}; delete the file and rebuild the table"),
            )
        };
        let trunc = |_e: std::io::Error| fmt("file is truncated");
        let mut magic = [0u8; 8];
        r.get(&mut magic)
            .map_err(|_| fmt("not a roadpred UBODT file"))?;
        if &magic != MAGIC {
            return Err(fmt("not a roadpred UBODT file (bad magic)"));
        }
        let version = u32::from_le_bytes(r.array().map_err(trunc)?);
        if version != VERSION {
            return Err(fmt(&format!(
                "file version {version}, this roadpred reads version {VERSION}"
            )));
        }
        let fp_len = u32::from_le_bytes(r.array().map_err(trunc)?) as u64;
        if fp_len > 4096 {
            return Err(fmt("corrupt header (fingerprint length)"));
        }
        let mut fp = vec![0u8; fp_len as usize];
        r.get(&mut fp).map_err(trunc)?;
        let fp = String::from_utf8(fp).map_err(|_| fmt("corrupt header (fingerprint)"))?;
        let file_delta = f64::from_le_bytes(r.array().map_err(trunc)?);
        let n_nodes = u64::from_le_bytes(r.array().map_err(trunc)?);
        let n_segments = u64::from_le_bytes(r.array().map_err(trunc)?);
        let n_rows = u64::from_le_bytes(r.array().map_err(trunc)?);
        if let Some(want) = fingerprint {
            if want != fp {
                return Err(Error::new(
                    ErrorKind::Mismatch,
                    format!(
                        "UBODT {p} was built for network {fp:?}, not for this network {want:?}; \
                         rebuild it for this network"
                    ),
                ));
            }
        }
        if let Some(want) = delta_m {
            if want != file_delta {
                return Err(Error::new(
                    ErrorKind::Mismatch,
                    format!(
                        "UBODT {p} was built with delta_m = {file_delta}, not {want}; \
                         rebuild it with the wanted delta_m"
                    ),
                ));
            }
        }
        if n_nodes != g.n_nodes() as u64 || n_segments != g.n_segments() as u64 {
            return Err(Error::new(
                ErrorKind::Mismatch,
                format!(
                    "UBODT {p} has {n_nodes} nodes and {n_segments} segments, the network has {} \
                     and {}; rebuild it for this network",
                    g.n_nodes(),
                    g.n_segments()
                ),
            ));
        }
        // Sizes must agree with the file length before anything large is allocated.
        let header = 8 + 4 + 4 + fp_len + 8 * 4;
        let body = (n_nodes + 1)
            .checked_mul(8)
            .and_then(|o| o.checked_add(n_nodes * 4))
            .and_then(|o| n_rows.checked_mul(12).and_then(|r| r.checked_add(o)));
        match body.and_then(|b| b.checked_add(header + 8)) {
            Some(total) if total == file_len => {}
            Some(total) if total > file_len => return Err(fmt("file is truncated")),
            _ => return Err(fmt("file size does not match its header")),
        }
        let offsets: Vec<u64> =
            read_col(&mut r, n_nodes as usize + 1, u64::from_le_bytes).map_err(trunc)?;
        let rank: Vec<u32> =
            read_col(&mut r, n_nodes as usize, u32::from_le_bytes).map_err(trunc)?;
        let key: Vec<u32> = read_col(&mut r, n_rows as usize, u32::from_le_bytes).map_err(trunc)?;
        let dist: Vec<f32> =
            read_col(&mut r, n_rows as usize, f32::from_le_bytes).map_err(trunc)?;
        let prev_edge: Vec<u32> =
            read_col(&mut r, n_rows as usize, u32::from_le_bytes).map_err(trunc)?;
        let expect = r.hash;
        let mut tail = [0u8; 8];
        r.inner.read_exact(&mut tail).map_err(trunc)?;
        if u64::from_le_bytes(tail) != expect {
            return Err(fmt("checksum mismatch (the file is corrupt)"));
        }
        // Validate every index so that lookups and path walks can never go out of range.
        if offsets[0] != 0
            || offsets[n_nodes as usize] != n_rows
            || offsets.windows(2).any(|w| w[0] > w[1])
        {
            return Err(fmt("corrupt row offsets"));
        }
        // `rank` must be a permutation; `node[k]` inverts it.
        let mut node = vec![u32::MAX; n_nodes as usize];
        for (n, &k) in rank.iter().enumerate() {
            if k as u64 >= n_nodes || node[k as usize] != u32::MAX {
                return Err(fmt("corrupt node ranks"));
            }
            node[k as usize] = n as u32;
        }
        let vs = g.v();
        for s in 0..n_nodes as usize {
            let (a, b) = (offsets[s] as usize, offsets[s + 1] as usize);
            let t = &key[a..b];
            if t.windows(2).any(|w| w[0] >= w[1]) {
                return Err(fmt(&format!("rows of source {s} are not sorted")));
            }
            for i in a..b {
                let e = prev_edge[i];
                if key[i] as u64 >= n_nodes
                    || e as u64 >= n_segments
                    || vs[e as usize] != node[key[i] as usize]
                    || !(dist[i] >= 0.0 && dist[i].is_finite())
                {
                    return Err(fmt(&format!("corrupt row {i}")));
                }
            }
        }
        Ok(Self {
            delta_m: file_delta,
            fingerprint: fp,
            n_nodes: n_nodes as u32,
            n_segments: n_segments as u32,
            offsets,
            rank,
            key,
            dist,
            prev_edge,
        })
    }
}

/// A reader or writer that hashes every byte that passes through it (64-bit FNV-1a variant
/// over 8-byte words, enough to catch corruption; not a cryptographic checksum).
struct Hashed<T> {
    inner: T,
    hash: u64,
}

impl<T> Hashed<T> {
    fn new(inner: T) -> Self {
        Self {
            inner,
            hash: 0xcbf2_9ce4_8422_2325,
        }
    }
    fn mix(&mut self, bytes: &[u8]) {
        let mut h = self.hash;
        for c in bytes.chunks(8) {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            h = (h ^ u64::from_le_bytes(w)).wrapping_mul(0x0000_0100_0000_01b3);
            h ^= h >> 29;
        }
        self.hash = h;
    }
}

impl<W: Write> Hashed<W> {
    fn put(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.mix(bytes);
        self.inner.write_all(bytes)
    }
}

impl<R: Read> Hashed<R> {
    fn get(&mut self, buf: &mut [u8]) -> std::io::Result<()> {
        self.inner.read_exact(buf)?;
        self.mix(buf);
        Ok(())
    }
    fn array<const N: usize>(&mut self) -> std::io::Result<[u8; N]> {
        let mut a = [0u8; N];
        self.get(&mut a)?;
        Ok(a)
    }
}

/// Elements per I/O chunk; writer and reader must use the same value (the hash is per chunk).
const IO_CHUNK: usize = 1 << 16;

fn write_col<W: Write, T: Copy, const N: usize>(
    w: &mut Hashed<W>,
    col: &[T],
    to: impl Fn(T) -> [u8; N],
) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(IO_CHUNK * N);
    for chunk in col.chunks(IO_CHUNK) {
        buf.clear();
        for &x in chunk {
            buf.extend_from_slice(&to(x));
        }
        w.put(&buf)?;
    }
    Ok(())
}

fn read_col<R: Read, T, const N: usize>(
    r: &mut Hashed<R>,
    n: usize,
    from: impl Fn([u8; N]) -> T,
) -> std::io::Result<Vec<T>> {
    let mut out = Vec::with_capacity(n);
    let mut buf = vec![0u8; IO_CHUNK * N];
    let mut left = n;
    while left > 0 {
        let m = left.min(IO_CHUNK);
        let b = &mut buf[..m * N];
        r.get(b)?;
        for c in b.chunks_exact(N) {
            out.push(from(c.try_into().expect("chunk of N bytes")));
        }
        left -= m;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::lattice;

    #[test]
    fn distances_are_manhattan_on_a_lattice() {
        let g = lattice(6, 5, 10.0);
        let ub = Ubodt::build(&g, 35.0, "x").unwrap();
        for s in 0..30u32 {
            for t in 0..30u32 {
                let d = ((s % 6) as i32 - (t % 6) as i32).abs()
                    + ((s / 6) as i32 - (t / 6) as i32).abs();
                let d = d as f64 * 10.0;
                match ub.get(s, t) {
                    Some(r) => {
                        assert!(s != t && d <= 35.0);
                        assert_eq!(r.dist, d);
                        assert_eq!(g.v()[r.prev_edge as usize], t);
                        let mut p = Vec::new();
                        assert!(ub.path(&g, s, t, &mut p));
                        assert_eq!(g.u()[p[0] as usize], s);
                        assert_eq!(g.v()[*p.last().unwrap() as usize], t);
                        for w in p.windows(2) {
                            assert!(g.is_successor(w[0], w[1]));
                        }
                        let total: f64 = p.iter().map(|&e| g.length_m()[e as usize]).sum();
                        assert_eq!(total, d);
                    }
                    None => assert!(s == t || d > 35.0, "missing {s}->{t} at {d}"),
                }
            }
        }
        assert!(ub.get(99, 0).is_none());
    }

    #[test]
    fn thread_count_does_not_change_the_table() {
        let g = lattice(9, 7, 10.0);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let three = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let a = one.install(|| Ubodt::build(&g, 60.0, "x").unwrap());
        let b = three.install(|| Ubodt::build(&g, 60.0, "x").unwrap());
        assert_eq!(a.offsets, b.offsets);
        assert_eq!(a.key, b.key);
        assert_eq!(a.rank, b.rank);
        assert_eq!(a.dist, b.dist);
        assert_eq!(a.prev_edge, b.prev_edge);
    }

    #[test]
    fn save_load_round_trip_and_errors() {
        let g = lattice(5, 5, 10.0);
        let ub = Ubodt::build(&g, 30.0, "net-a").unwrap();
        let dir = std::env::temp_dir().join(format!("rp-ubodt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("u.bin");
        ub.save(&f).unwrap();
        let back = Ubodt::load(&f, &g, Some("net-a"), Some(30.0)).unwrap();
        assert_eq!(back.key, ub.key);
        assert_eq!(back.rank, ub.rank);
        assert_eq!(back.dist, ub.dist);
        assert_eq!(back.prev_edge, ub.prev_edge);
        assert_eq!(back.fingerprint(), "net-a");

        let e = Ubodt::load(&f, &g, Some("net-b"), None).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Mismatch);
        let e = Ubodt::load(&f, &g, None, Some(31.0)).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Mismatch);
        let other = lattice(4, 5, 10.0);
        assert_eq!(
            Ubodt::load(&f, &other, None, None).unwrap_err().kind,
            ErrorKind::Mismatch
        );

        let bytes = std::fs::read(&f).unwrap();
        for cut in [0, 5, 20, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&f, &bytes[..cut]).unwrap();
            let e = Ubodt::load(&f, &g, None, None).unwrap_err();
            assert_eq!(e.kind, ErrorKind::Format, "cut at {cut}: {e}");
        }
        let mut bad = bytes.clone();
        let i = bytes.len() - 20;
        bad[i] ^= 0x40;
        std::fs::write(&f, &bad).unwrap();
        let e = Ubodt::load(&f, &g, None, None).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Format);
        assert!(e.message.contains("checksum"), "{e}");
        let mut bad = bytes.clone();
        bad[0] = b'X';
        std::fs::write(&f, &bad).unwrap();
        assert!(Ubodt::load(&f, &g, None, None)
            .unwrap_err()
            .message
            .contains("magic"));
        let mut bad = bytes;
        bad[8] = 9;
        std::fs::write(&f, &bad).unwrap();
        assert!(Ubodt::load(&f, &g, None, None)
            .unwrap_err()
            .message
            .contains("version"));
        assert_eq!(
            Ubodt::load(&dir.join("missing"), &g, None, None)
                .unwrap_err()
                .kind,
            ErrorKind::Io
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rejects_bad_delta() {
        let g = lattice(2, 2, 1.0);
        assert!(Ubodt::build(&g, f64::NAN, "x").is_err());
        assert!(Ubodt::build(&g, -1.0, "x").is_err());
    }
}
