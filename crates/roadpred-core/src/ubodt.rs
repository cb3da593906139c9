//! The Upper-Bounded Origin-Destination Table (UBODT) of Fast Map Matching.
//!
//! For every intersection `s` a bounded Dijkstra over the directed segments keeps each node
//! `t` whose network distance from `s` is at most `delta_m`, with that distance and the last
//! segment of the shortest path (`prev_edge`). Rows are grouped by source (one block per source,
//! CSR byte offsets, so the source is implicit) and sorted by target, so a lookup is a binary
//! search inside one source's block: its cost depends on the size of that block only.
//!
//! # Row layout (9 bytes)
//!
//! A block of `n` rows is `key: [u32; n]`, `dist: [f32; n]`, `prev: [u8; n]`, padded to 4
//! bytes. `key` is not the target's node index but its rank in a Morton (Z-order) sort of the
//! node coordinates: the targets looked up together (the candidates of one GPS point) are near
//! each other, so their binary searches end in the same few cache lines. `prev` is the index of
//! the last segment among the segments that end at the target (`Graph::in_segments`), which is
//! below 256 on any road network; a graph with a node of in-degree above 255 gets a `u32` column
//! of segment indices instead (12 bytes per row). Version 1 stored a `u32` segment index and a
//! `u64` row offset per source (12 bytes per row); FMM's record takes 28 bytes plus its
//! hash-chain pointer.
//!
//! # File and memory map
//!
//! A saved table is the same bytes as the table in memory, so [`Ubodt::load`] maps the file
//! (`memmap2`) instead of reading it: loading costs the checks below, not the table's size, and
//! worker processes that map the same file share one copy in the page cache. The file is
//! `header (4096 bytes) | blocks | block offsets (u64 per source + 1) | ranks (u32 per node) |
//! chunk checksums (u64 per 4 MiB of blocks)`. The header holds the version, the network
//! fingerprint, delta_m, the counts, and a checksum over the header, offsets, ranks and chunk
//! checksums ("index checksum").
//!
//! What a load verifies, and why not more: the index checksum, the file length, the offsets
//! (rising, 4-aligned, each block's size consistent with its row count) and the ranks (a
//! permutation) on every load: that is `O(nodes)` bytes, well under a millisecond on a city,
//! and it catches truncation, zeroing and any bit flip outside the blocks. The blocks (all but a
//! few MB of a multi-GB table) are checked chunk by chunk: all of them when the table is at
//! most 64 MiB, otherwise the first, the last and 14 spread between; [`Ubodt::verify`] checks
//! every chunk (in parallel) on demand. Reading a multi-GB file on every `match` just to hash
//! it would be the cost the memory map removes. A flipped bit in an unchecked chunk can make a
//! lookup wrong but never unsafe: every offset and index that a lookup or path walk follows is
//! bounds-checked, and a path walk ends in at most one step per row.
//!
//! Paths are rebuilt through `prev` links inside the source's own block: those links form the
//! shortest-path tree of that source's Dijkstra, so the walk always ends at the source.
//!
//! [`OnDemand`] computes the same rows lazily, per source, for jobs that touch a small part of
//! a big network; [`Routes`] is what the matcher reads, either of the two.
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
//! assert_eq!(ub.get(&g, 0, 1).unwrap().dist, 10.0);
//! assert!(ub.get(&g, 0, 2).is_none()); // 20 m > delta_m
//! let mut path = Vec::new();
//! assert!(ub.path(&g, 1, 2, &mut path));
//! assert_eq!(path, vec![1]);
//! ```

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering as AtomicOrdering};
use std::sync::{Arc, Mutex};

use memmap2::Mmap;
use rayon::prelude::*;

use crate::error::{Error, ErrorKind, Result};
use crate::graph::Graph;

/// File magic of a saved UBODT.
pub const MAGIC: &[u8; 8] = b"RPUBODT\0";
/// Version of the file layout written by [`Ubodt::save`].
pub const VERSION: u32 = 2;
/// Bytes of the fixed-size header; the blocks start here (page-aligned in a memory map).
const HEADER_LEN: usize = 4096;
/// Where the index checksum sits in the header (its last 8 bytes).
const INDEX_HASH_AT: usize = HEADER_LEN - 8;
/// Longest fingerprint the header holds.
const MAX_FINGERPRINT: usize = INDEX_HASH_AT - 112;
/// Bytes of blocks per chunk checksum (smaller in unit tests, to test sampling on small tables).
const CHUNK_BYTES: u64 = if cfg!(test) { 1 << 10 } else { 4 << 20 };
/// Tables with at most this many bytes of blocks have every chunk verified on load.
const FULL_VERIFY_BYTES: u64 = if cfg!(test) { 16 << 10 } else { 64 << 20 };
/// Chunks verified on load in a larger table (first, last and the rest spread between).
const SAMPLED_CHUNKS: u64 = 16;

/// One UBODT row as returned by [`Ubodt::get`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// Network distance from the source node to the target node.
    pub dist: f64,
    /// The last segment of the shortest path (it ends at the target node).
    pub prev_edge: u32,
}

#[derive(Debug, Clone, Copy)]
enum Prev<'a> {
    /// Index into `Graph::in_segments(target)`.
    Local(&'a [u8]),
    /// Segment index.
    Edge(&'a [u32]),
}

/// The rows of one source, sorted by `key`.
#[derive(Debug, Clone, Copy)]
pub struct Row<'a> {
    /// Morton rank of each target node (see [`Ubodt::key_of`]).
    pub key: &'a [u32],
    /// Network distance to each target.
    pub dist: &'a [f32],
    prev: Prev<'a>,
}

impl Row<'_> {
    pub fn len(&self) -> usize {
        self.key.len()
    }
    pub fn is_empty(&self) -> bool {
        self.key.is_empty()
    }
    /// The last segment of row `i`'s shortest path, whose target is node `target`; `None` when
    /// the row is inconsistent with the graph (only a corrupt table).
    #[inline]
    fn prev_edge(&self, g: &Graph, i: usize, target: u32) -> Option<u32> {
        match self.prev {
            Prev::Local(p) => g.in_segments(target).get(*p.get(i)? as usize).copied(),
            Prev::Edge(p) => p
                .get(i)
                .copied()
                .filter(|&e| (e as usize) < g.n_segments() && g.v()[e as usize] == target),
        }
    }
    fn find(&self, key: u32) -> Option<usize> {
        self.key.binary_search(&key).ok()
    }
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

/// A min-heap of `(distance, node)` keys packed in a `u128` (the bits of a non-negative `f64`
/// sort as the number does): pops in the order of `(distance, node)`, with integer compares.
#[derive(Default)]
struct MinHeap {
    h: BinaryHeap<Reverse<u128>>,
}

impl MinHeap {
    #[inline]
    fn push(&mut self, dist: f64, node: u32) {
        self.h
            .push(Reverse(((dist.to_bits() as u128) << 32) | node as u128));
    }
    #[inline]
    fn pop(&mut self) -> Option<(f64, u32)> {
        let Reverse(k) = self.h.pop()?;
        Some((f64::from_bits((k >> 32) as u64), k as u32))
    }
}

/// Reusable state of a bounded Dijkstra over intersections (one per thread).
pub struct Dijkstra {
    dist: Vec<f64>,
    prev: Vec<u32>,
    touched: Vec<u32>,
    heap: MinHeap,
}

/// What a bounded Dijkstra settled: `(node, dist, prev_edge)` in settling order, source excluded.
pub type Settled = Vec<(u32, f64, u32)>;

impl Dijkstra {
    pub fn new(n_nodes: usize) -> Self {
        Self {
            dist: vec![f64::INFINITY; n_nodes],
            prev: vec![u32::MAX; n_nodes],
            touched: Vec::new(),
            heap: MinHeap::default(),
        }
    }

    /// All nodes within `delta_m` of `source` (source excluded), in settling order.
    pub fn run(&mut self, g: &Graph, source: u32, delta_m: f64, out: &mut Settled) {
        out.clear();
        let lengths = g.length_m();
        let vs = g.v();
        self.dist[source as usize] = 0.0;
        self.touched.push(source);
        self.heap.push(0.0, source);
        while let Some((dist, node)) = self.heap.pop() {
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
                    self.heap.push(nd, w as u32);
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

/// The rows of `source` exactly as the table stores them: `(key, dist, prev_edge)` sorted by
/// key. [`Ubodt::build`] and [`OnDemand`] both call this, so their rows are equal.
fn source_rows(
    g: &Graph,
    rank: &[u32],
    dj: &mut Dijkstra,
    settled: &mut Settled,
    source: u32,
    delta_m: f64,
) -> Vec<(u32, f32, u32)> {
    dj.run(g, source, delta_m, settled);
    let mut row: Vec<(u32, f32, u32)> = settled
        .iter()
        .map(|&(t, d, e)| (rank[t as usize], d as f32, e))
        .collect();
    row.sort_unstable_by_key(|r| r.0);
    row
}

fn check_delta(delta_m: f64) -> Result<()> {
    if delta_m.is_finite() && delta_m >= 0.0 {
        Ok(())
    } else {
        Err(Error::new(
            ErrorKind::InvalidValue,
            format!("delta_m = {delta_m} must be a finite non-negative distance"),
        ))
    }
}

/// Bytes of a block of `n` rows (`row` bytes each), padded to 4.
fn block_bytes(n: u64, row: u64) -> u64 {
    (n * row).div_ceil(4) * 4
}

/// Append the block of `rows` (see the module docs) to `out`.
fn encode_block(g: &Graph, rows: &[(u32, f32, u32)], width: u64, out: &mut Vec<u8>) {
    let start = out.len();
    for r in rows {
        out.extend_from_slice(&r.0.to_le_bytes());
    }
    for r in rows {
        out.extend_from_slice(&r.1.to_le_bytes());
    }
    let vs = g.v();
    for &(_, _, e) in rows {
        if width == 1 {
            let local = g
                .in_segments(vs[e as usize])
                .binary_search(&e)
                .expect("the last segment of a path ends at its target");
            out.push(local as u8);
        } else {
            out.extend_from_slice(&e.to_le_bytes());
        }
    }
    let want = start + block_bytes(rows.len() as u64, 8 + width) as usize;
    out.resize(want, 0);
}

/// A 64-bit checksum over 4 independent lanes of 8-byte words (FNV-1a-like multiply and
/// xor-shift, each step a bijection: one flipped bit always changes the result). Not
/// cryptographic; fast enough (several GB/s per core) to check a whole table on demand.
fn checksum(bytes: &[u8]) -> u64 {
    const P: u64 = 0x0000_0100_0000_01b3;
    let mut h = [
        0xcbf2_9ce4_8422_2325u64,
        0x8422_2325_cbf2_9ce4,
        0x9e37_79b9_7f4a_7c15,
        0x7f4a_7c15_9e37_79b9,
    ];
    let step = |h: &mut [u64; 4], c: &[u8]| {
        for (i, lane) in h.iter_mut().enumerate() {
            let w = u64::from_le_bytes(c[i * 8..i * 8 + 8].try_into().expect("8 bytes"));
            *lane = (*lane ^ w).wrapping_mul(P);
            *lane ^= *lane >> 29;
        }
    };
    let mut chunks = bytes.chunks_exact(32);
    for c in &mut chunks {
        step(&mut h, c);
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        let mut last = [0u8; 32];
        last[..rest.len()].copy_from_slice(rest);
        step(&mut h, &last);
    }
    let mut x = bytes.len() as u64;
    for lane in h {
        x = (x ^ lane).wrapping_mul(P);
        x ^= x >> 29;
    }
    x
}

/// Checksums of `blocks` in chunks of [`CHUNK_BYTES`], in parallel.
fn chunk_checksums(blocks: &[u8]) -> Vec<u64> {
    blocks
        .par_chunks(CHUNK_BYTES as usize)
        .map(checksum)
        .collect()
}

/// Byte positions of the sections of a file with `n` nodes and `blocks_len` bytes of blocks.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Layout {
    blocks_len: u64,
    offsets_pos: u64,
    rank_pos: u64,
    hashes_pos: u64,
    n_hashes: u64,
    file_len: u64,
}

impl Layout {
    fn new(n_nodes: u64, blocks_len: u64) -> Option<Self> {
        let offsets_pos = (HEADER_LEN as u64).checked_add(blocks_len)?.div_ceil(8) * 8;
        let rank_pos = offsets_pos.checked_add((n_nodes + 1).checked_mul(8)?)?;
        let hashes_pos = rank_pos.checked_add(n_nodes.checked_mul(4)?)?.div_ceil(8) * 8;
        let n_hashes = blocks_len.div_ceil(CHUNK_BYTES);
        let file_len = hashes_pos.checked_add(n_hashes.checked_mul(8)?)?;
        Some(Self {
            blocks_len,
            offsets_pos,
            rank_pos,
            hashes_pos,
            n_hashes,
            file_len,
        })
    }
}

/// Bytes behind a table: a read-only memory map of its file, or 8-aligned heap memory.
enum Storage {
    Map(Mmap),
    Heap { words: Vec<u64>, len: usize },
}

impl Storage {
    fn bytes(&self) -> &[u8] {
        match self {
            Storage::Map(m) => m,
            Storage::Heap { words, len } => &as_bytes(words)[..*len],
        }
    }
}

fn as_bytes(words: &[u64]) -> &[u8] {
    // SAFETY: any u64 is 8 initialised bytes; u8 has no alignment requirement.
    unsafe { std::slice::from_raw_parts(words.as_ptr().cast::<u8>(), words.len() * 8) }
}

/// Types that may be read straight from table bytes (every bit pattern is a valid value).
trait Plain: Copy {}
impl Plain for u32 {}
impl Plain for f32 {}
impl Plain for u64 {}

/// View `bytes` as a slice of `T`. The table's layout keeps every section aligned (checked on
/// load), so a misaligned view is a bug, not bad input.
fn cast<T: Plain>(bytes: &[u8]) -> &[T] {
    // SAFETY: `T: Plain` accepts every bit pattern; `align_to` only hands out aligned elements.
    let (pre, mid, post) = unsafe { bytes.align_to::<T>() };
    assert!(
        pre.is_empty() && post.is_empty(),
        "misaligned UBODT section"
    );
    mid
}

#[cfg(not(target_endian = "little"))]
compile_error!("the UBODT file is little-endian and memory-mapped as is");

/// Sources per parallel batch: bounds the extra memory held while rows are gathered.
const BATCH: usize = 512;

/// Where a build writes its bytes: a file (then memory-mapped) or heap memory.
trait Sink {
    fn put(&mut self, bytes: &[u8]) -> Result<()>;
}

struct HeapSink {
    words: Vec<u64>,
    len: usize,
}

impl Sink for HeapSink {
    fn put(&mut self, bytes: &[u8]) -> Result<()> {
        let end = self.len + bytes.len();
        self.words.resize(end.div_ceil(8), 0);
        // SAFETY: as in `as_bytes`; the words are owned and now hold at least `end` bytes.
        let all = unsafe {
            std::slice::from_raw_parts_mut(
                self.words.as_mut_ptr().cast::<u8>(),
                self.words.len() * 8,
            )
        };
        all[self.len..end].copy_from_slice(bytes);
        self.len = end;
        Ok(())
    }
}

struct FileSink<'p> {
    w: BufWriter<File>,
    path: &'p Path,
}

impl FileSink<'_> {
    fn err(&self, e: std::io::Error) -> Error {
        Error::new(
            ErrorKind::Io,
            format!("cannot write UBODT {}: {e}", self.path.display()),
        )
    }
}

impl Sink for FileSink<'_> {
    fn put(&mut self, bytes: &[u8]) -> Result<()> {
        self.w.write_all(bytes).map_err(|e| self.err(e))
    }
}

/// The numbers of a table that the header holds.
struct Meta {
    delta_m: f64,
    fingerprint: String,
    n_nodes: u64,
    n_segments: u64,
    n_rows: u64,
    width: u64,
}

fn header_bytes(m: &Meta, l: &Layout) -> Vec<u8> {
    let mut h = Vec::with_capacity(HEADER_LEN);
    h.extend_from_slice(MAGIC);
    h.extend_from_slice(&VERSION.to_le_bytes());
    h.extend_from_slice(&(m.width as u32).to_le_bytes());
    h.extend_from_slice(&m.delta_m.to_le_bytes());
    for x in [
        m.n_nodes,
        m.n_segments,
        m.n_rows,
        l.blocks_len,
        l.offsets_pos,
        l.rank_pos,
        l.hashes_pos,
        l.n_hashes,
        CHUNK_BYTES,
        l.file_len,
    ] {
        h.extend_from_slice(&x.to_le_bytes());
    }
    h.extend_from_slice(&(m.fingerprint.len() as u32).to_le_bytes());
    h.extend_from_slice(&0u32.to_le_bytes());
    h.extend_from_slice(m.fingerprint.as_bytes());
    h.resize(HEADER_LEN, 0);
    h
}

/// Checksum of the header (without its last 8 bytes) and the index sections.
fn index_checksum(header: &[u8], offsets: &[u8], rank: &[u8], hashes: &[u8]) -> u64 {
    let parts = [
        checksum(&header[..INDEX_HASH_AT]),
        checksum(offsets),
        checksum(rank),
        checksum(hashes),
    ];
    let mut b = Vec::with_capacity(32);
    for p in parts {
        b.extend_from_slice(&p.to_le_bytes());
    }
    checksum(&b)
}

/// An estimate of a table's size before it is built (see [`Ubodt::estimate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Rows (source-target pairs within delta_m).
    pub rows: f64,
    /// Bytes of the file (and of the table in memory).
    pub bytes: f64,
    /// Mean rows per source in the sample.
    pub rows_per_source: f64,
    /// Sources sampled.
    pub sampled: usize,
}

/// The table: the rows of source `s` are block `offsets[s]..offsets[s + 1]`, sorted by `key`
/// (`key = rank[target]`).
pub struct Ubodt {
    storage: Storage,
    delta_m: f64,
    fingerprint: String,
    n_nodes: u32,
    n_segments: u32,
    n_rows: u64,
    width: u64,
    layout: Layout,
    offsets: Vec<u64>,
    rank: Vec<u32>,
}

impl std::fmt::Debug for Ubodt {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ubodt")
            .field("delta_m", &self.delta_m)
            .field("fingerprint", &self.fingerprint)
            .field("n_nodes", &self.n_nodes)
            .field("n_rows", &self.n_rows)
            .field("mapped", &self.is_mapped())
            .finish()
    }
}

impl Ubodt {
    /// Run a bounded Dijkstra (up to `delta_m`) from every node, in parallel over sources on the
    /// current rayon pool, into heap memory. The result does not depend on the number of
    /// threads.
    pub fn build(g: &Graph, delta_m: f64, fingerprint: &str) -> Result<Self> {
        let mut sink = HeapSink {
            words: Vec::new(),
            len: 0,
        };
        let (meta, layout, offsets, rank) = Self::write(g, delta_m, fingerprint, &mut sink, |s| {
            Ok(chunk_checksums(&as_bytes(&s.words)[HEADER_LEN..s.len]))
        })?;
        let header = header_bytes(&meta, &layout);
        let bytes =
            |s: &HeapSink, a: u64, b: u64| as_bytes(&s.words)[a as usize..b as usize].to_vec();
        let hash = index_checksum(
            &header,
            &bytes(&sink, layout.offsets_pos, layout.rank_pos),
            &bytes(&sink, layout.rank_pos, layout.rank_pos + 4 * meta.n_nodes),
            &bytes(&sink, layout.hashes_pos, layout.file_len),
        );
        let mut header = header;
        header[INDEX_HASH_AT..].copy_from_slice(&hash.to_le_bytes());
        // SAFETY: as in `HeapSink::put`; the header is the first HEADER_LEN bytes.
        let all = unsafe {
            std::slice::from_raw_parts_mut(
                sink.words.as_mut_ptr().cast::<u8>(),
                sink.words.len() * 8,
            )
        };
        all[..HEADER_LEN].copy_from_slice(&header);
        Ok(Self {
            storage: Storage::Heap {
                words: sink.words,
                len: sink.len,
            },
            delta_m,
            fingerprint: fingerprint.to_owned(),
            n_nodes: meta.n_nodes as u32,
            n_segments: meta.n_segments as u32,
            n_rows: meta.n_rows,
            width: meta.width,
            layout,
            offsets,
            rank,
        })
    }

    /// Build the table straight into the file `path` (the caller makes it atomic by writing to
    /// a temporary path) and map it: the rows never sit in heap memory all at once, so a table
    /// larger than memory can be built.
    pub fn build_file(g: &Graph, delta_m: f64, fingerprint: &str, path: &Path) -> Result<Self> {
        let ctx = |e: std::io::Error| {
            Error::new(
                ErrorKind::Io,
                format!("cannot write UBODT {}: {e}", path.display()),
            )
        };
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)
            .map_err(ctx)?;
        let mut sink = FileSink {
            w: BufWriter::with_capacity(1 << 20, file.try_clone().map_err(ctx)?),
            path,
        };
        let (meta, layout, _, _) = Self::write(g, delta_m, fingerprint, &mut sink, |s| {
            s.w.flush().map_err(|e| s.err(e))?;
            if s.w.get_ref().metadata().map_err(|e| s.err(e))?.len() == HEADER_LEN as u64 {
                return Ok(Vec::new());
            }
            // SAFETY: the file was just written by this process and is not shared yet.
            let map = unsafe { Mmap::map(s.w.get_ref()) }.map_err(|e| s.err(e))?;
            Ok(chunk_checksums(&map[HEADER_LEN..]))
        })?;
        let mut w = sink.w;
        w.flush().map_err(ctx)?;
        drop(w);
        // SAFETY: as above.
        let map = unsafe { Mmap::map(&file) }.map_err(ctx)?;
        let l = &layout;
        let mut header = header_bytes(&meta, l);
        let hash = index_checksum(
            &header,
            &map[l.offsets_pos as usize..l.rank_pos as usize],
            &map[l.rank_pos as usize..(l.rank_pos + 4 * meta.n_nodes) as usize],
            &map[l.hashes_pos as usize..l.file_len as usize],
        );
        drop(map);
        header[INDEX_HASH_AT..].copy_from_slice(&hash.to_le_bytes());
        let mut file = file;
        file.seek(SeekFrom::Start(0)).map_err(ctx)?;
        file.write_all(&header).map_err(ctx)?;
        file.flush().map_err(ctx)?;
        drop(file);
        Self::load(path, g, Some(fingerprint), Some(delta_m))
    }

    /// Write header placeholder, blocks, offsets, ranks and chunk checksums to `sink`;
    /// `hash_blocks` returns the chunk checksums of the blocks written so far.
    #[allow(clippy::type_complexity)]
    fn write<S: Sink>(
        g: &Graph,
        delta_m: f64,
        fingerprint: &str,
        sink: &mut S,
        hash_blocks: impl FnOnce(&mut S) -> Result<Vec<u64>>,
    ) -> Result<(Meta, Layout, Vec<u64>, Vec<u32>)> {
        check_delta(delta_m)?;
        if fingerprint.len() > MAX_FINGERPRINT {
            return Err(Error::new(
                ErrorKind::InvalidValue,
                format!(
                    "fingerprint of {} bytes is longer than {MAX_FINGERPRINT}",
                    fingerprint.len()
                ),
            ));
        }
        let n = g.n_nodes();
        let width: u64 = if g.max_in_degree() <= 255 { 1 } else { 4 };
        let rank = morton_rank(g);
        sink.put(&[0u8; HEADER_LEN])?;
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0u64);
        let mut n_rows = 0u64;
        let sources: Vec<u32> = (0..n as u32).collect();
        for batch in sources.chunks(BATCH) {
            let blocks: Vec<(u64, Vec<u8>)> = batch
                .par_iter()
                .map_init(
                    || (Dijkstra::new(n), Settled::new()),
                    |(dj, settled), &s| {
                        let row = source_rows(g, &rank, dj, settled, s, delta_m);
                        let mut out = Vec::new();
                        encode_block(g, &row, width, &mut out);
                        (row.len() as u64, out)
                    },
                )
                .collect();
            for (rows, block) in blocks {
                sink.put(&block)?;
                n_rows += rows;
                offsets.push(offsets.last().expect("starts with 0") + block.len() as u64);
            }
        }
        let blocks_len = *offsets.last().expect("starts with 0");
        let layout = Layout::new(n as u64, blocks_len).ok_or_else(|| {
            Error::new(ErrorKind::InvalidValue, "the table is too large to address")
        })?;
        let hashes = hash_blocks(sink)?;
        let pad = |sink: &mut S, at: u64, to: u64| sink.put(&vec![0u8; (to - at) as usize]);
        pad(sink, HEADER_LEN as u64 + blocks_len, layout.offsets_pos)?;
        let mut buf = Vec::with_capacity(8 * (n + 1));
        for o in &offsets {
            buf.extend_from_slice(&o.to_le_bytes());
        }
        sink.put(&buf)?;
        buf.clear();
        for r in &rank {
            buf.extend_from_slice(&r.to_le_bytes());
        }
        sink.put(&buf)?;
        pad(sink, layout.rank_pos + 4 * n as u64, layout.hashes_pos)?;
        buf.clear();
        for h in &hashes {
            buf.extend_from_slice(&h.to_le_bytes());
        }
        sink.put(&buf)?;
        let meta = Meta {
            delta_m,
            fingerprint: fingerprint.to_owned(),
            n_nodes: n as u64,
            n_segments: g.n_segments() as u64,
            n_rows,
            width,
        };
        Ok((meta, layout, offsets, rank))
    }

    /// Estimate the size of the table for `g` and `delta_m` from a bounded Dijkstra over
    /// `samples` sources spread over the node indices (all nodes when there are fewer), without
    /// building it.
    pub fn estimate(g: &Graph, delta_m: f64, samples: usize) -> Result<Estimate> {
        check_delta(delta_m)?;
        let n = g.n_nodes();
        let k = samples.clamp(1, n.max(1)).min(n);
        let width: f64 = if g.max_in_degree() <= 255 { 1.0 } else { 4.0 };
        let total: usize = (0..k)
            .into_par_iter()
            .map_init(
                || (Dijkstra::new(n), Settled::new()),
                |(dj, settled), i| {
                    dj.run(
                        g,
                        ((i as u64 * n as u64) / k as u64) as u32,
                        delta_m,
                        settled,
                    );
                    settled.len()
                },
            )
            .sum();
        let per = if k == 0 { 0.0 } else { total as f64 / k as f64 };
        let rows = per * n as f64;
        let bytes = rows * (8.0 + width) + n as f64 * (12.0 + 1.5) + HEADER_LEN as f64;
        Ok(Estimate {
            rows,
            bytes,
            rows_per_source: per,
            sampled: k,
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
        self.n_rows as usize
    }
    /// Bytes of the table (the file size; mapped pages are shared and loaded on first touch).
    pub fn memory_bytes(&self) -> usize {
        self.storage.bytes().len()
    }
    /// Bytes per row of the row blocks (9 on road networks, see the module docs).
    pub fn row_bytes(&self) -> usize {
        8 + self.width as usize
    }
    /// Is the table a memory map of its file (rather than heap memory)?
    pub fn is_mapped(&self) -> bool {
        matches!(self.storage, Storage::Map(_))
    }

    /// Does this table belong to `g` (same node and segment counts)?
    pub fn fits(&self, g: &Graph) -> bool {
        self.n_nodes as usize == g.n_nodes() && self.n_segments as usize == g.n_segments()
    }

    /// The search key of node `n` in every row (see the module docs).
    #[inline]
    pub fn key_of(&self, n: u32) -> u32 {
        self.rank[n as usize]
    }

    /// The rows of one source, sorted by key (empty for an index out of range).
    #[inline]
    pub fn row(&self, source: u32) -> Row<'_> {
        let s = source as usize;
        if s >= self.n_nodes as usize {
            return Row {
                key: &[],
                dist: &[],
                prev: Prev::Edge(&[]),
            };
        }
        let (a, b) = (self.offsets[s] as usize, self.offsets[s + 1] as usize);
        let blk = &self.storage.bytes()[HEADER_LEN + a..HEADER_LEN + b];
        let n = (b - a) / self.row_bytes();
        let prev = if self.width == 1 {
            Prev::Local(&blk[8 * n..9 * n])
        } else {
            Prev::Edge(cast(&blk[8 * n..12 * n]))
        };
        Row {
            key: cast(&blk[..4 * n]),
            dist: cast(&blk[4 * n..8 * n]),
            prev,
        }
    }

    /// The row `source -> target`, or `None` when the target is farther than `delta_m`
    /// (or either index is out of range). `get(s, s)` is `None`: a node's distance to itself
    /// is 0 and needs no table.
    #[inline]
    pub fn get(&self, g: &Graph, source: u32, target: u32) -> Option<Record> {
        let k = *self.rank.get(target as usize)?;
        lookup(g, self.row(source), k, target)
    }

    /// Append to `out` the segments of the shortest path from node `source` to node `target`
    /// (nothing when they are equal). Returns `false`, leaving `out` unchanged, when the pair is
    /// not in the table.
    pub fn path(&self, g: &Graph, source: u32, target: u32, out: &mut Vec<u32>) -> bool {
        walk(g, &self.rank, self.row(source), source, target, out)
    }

    /// Write the table to `path` (the caller makes it atomic by writing to a temporary path).
    pub fn save(&self, path: &Path) -> Result<()> {
        let ctx = |e: std::io::Error| {
            Error::new(
                ErrorKind::Io,
                format!("cannot write UBODT {}: {e}", path.display()),
            )
        };
        let mut f = BufWriter::new(File::create(path).map_err(ctx)?);
        f.write_all(self.storage.bytes()).map_err(ctx)?;
        f.flush().map_err(ctx)
    }

    /// Map a table written by [`Ubodt::save`] or [`Ubodt::build_file`] and check it against
    /// `g` and, when given, the expected network fingerprint and delta_m. A truncated, corrupt or
    /// foreign file is an error (see the module docs for what is verified).
    pub fn load(
        path: &Path,
        g: &Graph,
        fingerprint: Option<&str>,
        delta_m: Option<f64>,
    ) -> Result<Self> {
        let p = path.display().to_string();
        let file = File::open(path)
            .map_err(|e| Error::new(ErrorKind::Io, format!("cannot open UBODT {p}: {e}")))?;
        let file_len = file
            .metadata()
            .map_err(|e| Error::new(ErrorKind::Io, format!("cannot open UBODT {p}: {e}")))?
            .len();
        let fmt = |what: &str| {
            Error::new(
                ErrorKind::Format,
                format!("UBODT {p}: {what}; delete the file and rebuild the table"),
            )
        };
        if file_len < 8 {
            return Err(fmt("not a roadpred UBODT file (too short)"));
        }
        // SAFETY: the tool replaces table files by rename, never in place; a file changed
        // under the map by someone else can give wrong lookups, and every index is checked.
        let map = unsafe { Mmap::map(&file) }
            .map_err(|e| Error::new(ErrorKind::Io, format!("cannot map UBODT {p}: {e}")))?;
        let b: &[u8] = &map;
        if &b[..8] != MAGIC {
            return Err(fmt("not a roadpred UBODT file (bad magic)"));
        }
        if b.len() < 12 {
            return Err(fmt("file is truncated"));
        }
        let version = u32::from_le_bytes(b[8..12].try_into().expect("4 bytes"));
        if version != VERSION {
            return Err(fmt(&format!(
                "file version {version}, this roadpred reads version {VERSION}"
            )));
        }
        if b.len() < HEADER_LEN {
            return Err(fmt("file is truncated"));
        }
        let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().expect("4 bytes"));
        let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"));
        let width = u32_at(12) as u64;
        let file_delta = f64::from_le_bytes(b[16..24].try_into().expect("8 bytes"));
        let (n_nodes, n_segments, n_rows) = (u64_at(24), u64_at(32), u64_at(40));
        let stored = Layout {
            blocks_len: u64_at(48),
            offsets_pos: u64_at(56),
            rank_pos: u64_at(64),
            hashes_pos: u64_at(72),
            n_hashes: u64_at(80),
            file_len: u64_at(96),
        };
        let chunk = u64_at(88);
        let fp_len = u32_at(104) as usize;
        if fp_len > MAX_FINGERPRINT {
            return Err(fmt("corrupt header (fingerprint length)"));
        }
        let fp = String::from_utf8(b[112..112 + fp_len].to_vec())
            .map_err(|_| fmt("corrupt header (fingerprint)"))?;
        if stored.file_len > file_len {
            return Err(fmt("file is truncated"));
        }
        if stored.file_len != file_len
            || chunk != CHUNK_BYTES
            || !(width == 1 || width == 4)
            || n_nodes > u32::MAX as u64
            || Layout::new(n_nodes, stored.blocks_len) != Some(stored)
        {
            return Err(fmt("corrupt header (section sizes do not match the file)"));
        }
        let l = stored;
        let (offsets_b, rank_b, hashes_b) = (
            &b[l.offsets_pos as usize..l.rank_pos as usize],
            &b[l.rank_pos as usize..(l.rank_pos + 4 * n_nodes) as usize],
            &b[l.hashes_pos as usize..l.file_len as usize],
        );
        if index_checksum(&b[..HEADER_LEN], offsets_b, rank_b, hashes_b) != u64_at(INDEX_HASH_AT) {
            return Err(fmt("checksum mismatch (the file is corrupt)"));
        }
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
        if width == 1 && g.max_in_degree() > 255 {
            return Err(fmt("corrupt header (row width)"));
        }
        let offsets: Vec<u64> = cast::<u64>(offsets_b).to_vec();
        let rank: Vec<u32> = cast::<u32>(rank_b).to_vec();
        let row = 8 + width;
        let mut rows = 0u64;
        if offsets[0] != 0 || offsets[n_nodes as usize] != l.blocks_len {
            return Err(fmt("corrupt row offsets"));
        }
        for w in offsets.windows(2) {
            if w[1] < w[0] || w[0] % 4 != 0 {
                return Err(fmt("corrupt row offsets"));
            }
            let n = (w[1] - w[0]) / row;
            if block_bytes(n, row) != w[1] - w[0] {
                return Err(fmt("corrupt row offsets"));
            }
            rows += n;
        }
        if rows != n_rows {
            return Err(fmt("corrupt row count"));
        }
        let mut seen = vec![false; n_nodes as usize];
        for &k in &rank {
            if k as u64 >= n_nodes || std::mem::replace(&mut seen[k as usize], true) {
                return Err(fmt("corrupt node ranks"));
            }
        }
        let ub = Self {
            delta_m: file_delta,
            fingerprint: fp,
            n_nodes: n_nodes as u32,
            n_segments: n_segments as u32,
            n_rows,
            width,
            layout: l,
            offsets,
            rank,
            storage: Storage::Map(map),
        };
        let chunks: Vec<u64> = if l.blocks_len <= FULL_VERIFY_BYTES || l.n_hashes <= SAMPLED_CHUNKS
        {
            (0..l.n_hashes).collect()
        } else {
            (0..SAMPLED_CHUNKS)
                .map(|i| i * (l.n_hashes - 1) / (SAMPLED_CHUNKS - 1))
                .collect()
        };
        ub.verify_chunks(&chunks).map_err(|i| {
            fmt(&format!(
                "checksum mismatch in rows chunk {i} (the file is corrupt)"
            ))
        })?;
        Ok(ub)
    }

    /// Check the given row chunks against their checksums; `Err` holds the first bad chunk.
    fn verify_chunks(&self, chunks: &[u64]) -> std::result::Result<(), u64> {
        let b = self.storage.bytes();
        let l = &self.layout;
        let hashes: &[u64] = cast(&b[l.hashes_pos as usize..l.file_len as usize]);
        let blocks = &b[HEADER_LEN..HEADER_LEN + l.blocks_len as usize];
        match chunks
            .par_iter()
            .filter(|&&i| {
                let a = (i * CHUNK_BYTES) as usize;
                let e = (a + CHUNK_BYTES as usize).min(blocks.len());
                checksum(&blocks[a..e]) != hashes[i as usize]
            })
            .min()
        {
            Some(&i) => Err(i),
            None => Ok(()),
        }
    }

    /// Check every row chunk against its checksum (reads the whole table, in parallel).
    pub fn verify(&self) -> Result<()> {
        let all: Vec<u64> = (0..self.layout.n_hashes).collect();
        self.verify_chunks(&all).map_err(|i| {
            Error::new(
                ErrorKind::Format,
                format!("UBODT: checksum mismatch in rows chunk {i} (the table is corrupt)"),
            )
        })
    }
}

/// Look up `key` (of node `target`) in `row`.
#[inline]
fn lookup(g: &Graph, row: Row<'_>, key: u32, target: u32) -> Option<Record> {
    let i = row.find(key)?;
    Some(Record {
        dist: row.dist[i] as f64,
        prev_edge: row.prev_edge(g, i, target)?,
    })
}

/// Walk the `prev` links of `row` (the rows of `source`) from `target` back to `source`.
fn walk(
    g: &Graph,
    rank: &[u32],
    row: Row<'_>,
    source: u32,
    target: u32,
    out: &mut Vec<u32>,
) -> bool {
    if source == target {
        return true;
    }
    let start = out.len();
    let us = g.u();
    let mut cur = target;
    // A tree walk visits each row at most once; the bound only guards a corrupt table.
    for _ in 0..row.len() + 1 {
        let Some(r) = rank.get(cur as usize).and_then(|&k| lookup(g, row, k, cur)) else {
            break;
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

/// Rows of one source computed by [`OnDemand`].
#[derive(Debug)]
pub struct OwnedRow {
    key: Vec<u32>,
    dist: Vec<f32>,
    prev_edge: Vec<u32>,
}

impl OwnedRow {
    pub fn view(&self) -> Row<'_> {
        Row {
            key: &self.key,
            dist: &self.dist,
            prev: Prev::Edge(&self.prev_edge),
        }
    }
}

const SHARDS: usize = 64;

/// The UBODT without the table: the rows of a source are computed by a bounded Dijkstra the
/// first time the matcher asks for them and kept for the life of this value (one job), shared
/// by all threads. The rows are those [`Ubodt::build`] would store (the same function computes
/// both), so matching gives the same result either way.
pub struct OnDemand {
    delta_m: f64,
    n_nodes: u32,
    n_segments: u32,
    rank: Vec<u32>,
    shards: Vec<Mutex<HashMap<u32, Arc<OwnedRow>>>>,
    scratch: Mutex<Vec<(Dijkstra, Settled)>>,
    rows: AtomicU64,
    sources: AtomicU64,
}

impl std::fmt::Debug for OnDemand {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnDemand")
            .field("delta_m", &self.delta_m)
            .field("sources", &self.n_sources())
            .field("rows", &self.n_rows())
            .finish()
    }
}

impl OnDemand {
    pub fn new(g: &Graph, delta_m: f64) -> Result<Self> {
        check_delta(delta_m)?;
        Ok(Self {
            delta_m,
            n_nodes: g.n_nodes() as u32,
            n_segments: g.n_segments() as u32,
            rank: morton_rank(g),
            shards: (0..SHARDS).map(|_| Mutex::new(HashMap::new())).collect(),
            scratch: Mutex::new(Vec::new()),
            rows: AtomicU64::new(0),
            sources: AtomicU64::new(0),
        })
    }
    pub fn delta_m(&self) -> f64 {
        self.delta_m
    }
    pub fn n_nodes(&self) -> usize {
        self.n_nodes as usize
    }
    /// Sources whose rows have been computed so far.
    pub fn n_sources(&self) -> usize {
        self.sources.load(AtomicOrdering::Relaxed) as usize
    }
    /// Rows computed so far.
    pub fn n_rows(&self) -> usize {
        self.rows.load(AtomicOrdering::Relaxed) as usize
    }
    /// Bytes held by the computed rows (12 per row) and the node ranks.
    pub fn memory_bytes(&self) -> usize {
        self.n_rows() * 12 + self.rank.len() * 4
    }
    pub fn fits(&self, g: &Graph) -> bool {
        self.n_nodes as usize == g.n_nodes() && self.n_segments as usize == g.n_segments()
    }
    #[inline]
    pub fn key_of(&self, n: u32) -> u32 {
        self.rank[n as usize]
    }

    /// The rows of `source`, computed on first use (`g` must be the network of `new`).
    pub fn row(&self, g: &Graph, source: u32) -> Arc<OwnedRow> {
        let shard = &self.shards[source as usize % SHARDS];
        if let Some(r) = shard.lock().expect("no panics under the lock").get(&source) {
            return r.clone();
        }
        if source >= self.n_nodes {
            return Arc::new(OwnedRow {
                key: Vec::new(),
                dist: Vec::new(),
                prev_edge: Vec::new(),
            });
        }
        // Computed outside the lock; two threads may compute the same row, the result is equal.
        let (mut dj, mut settled) = self
            .scratch
            .lock()
            .expect("no panics under the lock")
            .pop()
            .unwrap_or_else(|| (Dijkstra::new(g.n_nodes()), Settled::new()));
        let rows = source_rows(g, &self.rank, &mut dj, &mut settled, source, self.delta_m);
        self.scratch
            .lock()
            .expect("no panics under the lock")
            .push((dj, settled));
        let row = Arc::new(OwnedRow {
            key: rows.iter().map(|r| r.0).collect(),
            dist: rows.iter().map(|r| r.1).collect(),
            prev_edge: rows.iter().map(|r| r.2).collect(),
        });
        let mut map = shard.lock().expect("no panics under the lock");
        map.entry(source)
            .or_insert_with(|| {
                self.rows
                    .fetch_add(rows.len() as u64, AtomicOrdering::Relaxed);
                self.sources.fetch_add(1, AtomicOrdering::Relaxed);
                row
            })
            .clone()
    }

    pub fn get(&self, g: &Graph, source: u32, target: u32) -> Option<Record> {
        let k = *self.rank.get(target as usize)?;
        lookup(g, self.row(g, source).view(), k, target)
    }

    pub fn path(&self, g: &Graph, source: u32, target: u32, out: &mut Vec<u32>) -> bool {
        if source == target {
            return true;
        }
        walk(
            g,
            &self.rank,
            self.row(g, source).view(),
            source,
            target,
            out,
        )
    }
}

/// Where the matcher reads network distances and paths: a table or on-demand rows.
#[derive(Debug, Clone, Copy)]
pub enum Routes<'a> {
    Table(&'a Ubodt),
    OnDemand(&'a OnDemand),
}

impl<'a> From<&'a Ubodt> for Routes<'a> {
    fn from(u: &'a Ubodt) -> Self {
        Routes::Table(u)
    }
}

impl<'a> From<&'a OnDemand> for Routes<'a> {
    fn from(o: &'a OnDemand) -> Self {
        Routes::OnDemand(o)
    }
}

/// The rows of one source: borrowed from a table or shared from an [`OnDemand`] memo.
pub enum RowRef<'a> {
    Table(Row<'a>),
    Memo(Arc<OwnedRow>),
}

impl RowRef<'_> {
    pub fn view(&self) -> Row<'_> {
        match self {
            RowRef::Table(r) => *r,
            RowRef::Memo(r) => r.view(),
        }
    }
}

impl<'a> Routes<'a> {
    pub fn delta_m(&self) -> f64 {
        match self {
            Routes::Table(u) => u.delta_m(),
            Routes::OnDemand(o) => o.delta_m(),
        }
    }
    pub fn n_nodes(&self) -> usize {
        match self {
            Routes::Table(u) => u.n_nodes(),
            Routes::OnDemand(o) => o.n_nodes(),
        }
    }
    pub fn fits(&self, g: &Graph) -> bool {
        match self {
            Routes::Table(u) => u.fits(g),
            Routes::OnDemand(o) => o.fits(g),
        }
    }
    #[inline]
    pub fn key_of(&self, n: u32) -> u32 {
        match self {
            Routes::Table(u) => u.key_of(n),
            Routes::OnDemand(o) => o.key_of(n),
        }
    }
    #[inline]
    pub fn row(&self, g: &Graph, source: u32) -> RowRef<'a> {
        match *self {
            Routes::Table(u) => RowRef::Table(u.row(source)),
            Routes::OnDemand(o) => RowRef::Memo(o.row(g, source)),
        }
    }
    pub fn get(&self, g: &Graph, source: u32, target: u32) -> Option<Record> {
        match self {
            Routes::Table(u) => u.get(g, source, target),
            Routes::OnDemand(o) => o.get(g, source, target),
        }
    }
    pub fn path(&self, g: &Graph, source: u32, target: u32, out: &mut Vec<u32>) -> bool {
        match self {
            Routes::Table(u) => u.path(g, source, target, out),
            Routes::OnDemand(o) => o.path(g, source, target, out),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::GraphInput;
    use crate::testutil::lattice;

    fn bytes(u: &Ubodt) -> Vec<u8> {
        u.storage.bytes().to_vec()
    }

    fn tmpdir(tag: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("rp-ubodt-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn distances_are_manhattan_on_a_lattice() {
        let g = lattice(6, 5, 10.0);
        let ub = Ubodt::build(&g, 35.0, "x").unwrap();
        assert_eq!(ub.row_bytes(), 9);
        for s in 0..30u32 {
            for t in 0..30u32 {
                let d = ((s % 6) as i32 - (t % 6) as i32).abs()
                    + ((s / 6) as i32 - (t / 6) as i32).abs();
                let d = d as f64 * 10.0;
                match ub.get(&g, s, t) {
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
        assert!(ub.get(&g, 99, 0).is_none());
        assert!(ub.get(&g, 0, 99).is_none());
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
        assert_eq!(bytes(&a), bytes(&b));
    }

    #[test]
    fn file_build_is_the_memory_build_and_maps() {
        let g = lattice(9, 7, 10.0);
        let dir = tmpdir("file");
        let f = dir.join("u.bin");
        let a = Ubodt::build(&g, 45.0, "fp").unwrap();
        let b = Ubodt::build_file(&g, 45.0, "fp", &f).unwrap();
        assert!(b.is_mapped() && !a.is_mapped());
        assert_eq!(bytes(&a), std::fs::read(&f).unwrap());
        assert_eq!(a.n_rows(), b.n_rows());
        b.verify().unwrap();
        // An empty table (delta_m 0) is a valid file too.
        let z = Ubodt::build_file(&g, 0.0, "fp", &dir.join("z.bin")).unwrap();
        assert_eq!(z.n_rows(), 0);
        assert!(z.get(&g, 0, 1).is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn on_demand_rows_equal_table_rows() {
        let g = lattice(7, 6, 10.0);
        let ub = Ubodt::build(&g, 42.0, "x").unwrap();
        let od = OnDemand::new(&g, 42.0).unwrap();
        for s in 0..42u32 {
            let (a, b) = (ub.row(s), od.row(&g, s));
            let b = b.view();
            assert_eq!(a.key, b.key);
            assert_eq!(a.dist, b.dist);
            for t in 0..42u32 {
                assert_eq!(ub.get(&g, s, t), od.get(&g, s, t));
                let (mut p, mut q) = (Vec::new(), Vec::new());
                assert_eq!(ub.path(&g, s, t, &mut p), od.path(&g, s, t, &mut q));
                assert_eq!(p, q);
            }
        }
        assert_eq!(od.n_sources(), 42);
        assert_eq!(od.n_rows(), ub.n_rows());
    }

    #[test]
    fn a_node_of_in_degree_above_255_gets_full_segment_ids() {
        // A star: 300 spokes into node 0 and back out.
        let n = 301u32;
        let (mut u, mut v, mut xy, mut off, mut len) = (vec![], vec![], vec![], vec![0u32], vec![]);
        for i in 1..n {
            let p = [i as f64, (i % 7) as f64];
            for (a, b) in [(i, 0), (0, i)] {
                u.push(a);
                v.push(b);
                let (pa, pb) = if a == 0 {
                    ([0.0, 0.0], p)
                } else {
                    (p, [0.0, 0.0])
                };
                xy.push(pa);
                xy.push(pb);
                off.push(xy.len() as u32);
                len.push(1.0 + i as f64 / 1000.0);
            }
        }
        let g = Graph::new(GraphInput {
            n_nodes: n,
            u,
            v,
            length_m: len,
            geom_offsets: off,
            xy,
            drop_uturns: false,
        })
        .unwrap();
        let ub = Ubodt::build(&g, 10.0, "star").unwrap();
        assert_eq!(ub.row_bytes(), 12);
        let mut p = Vec::new();
        assert!(ub.path(&g, 5, 200, &mut p));
        assert_eq!(p.len(), 2);
        let dir = tmpdir("star");
        ub.save(&dir.join("s.bin")).unwrap();
        let back = Ubodt::load(&dir.join("s.bin"), &g, None, None).unwrap();
        assert_eq!(back.get(&g, 5, 200), ub.get(&g, 5, 200));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn estimate_is_exact_when_every_source_is_sampled() {
        let g = lattice(9, 7, 10.0);
        let ub = Ubodt::build(&g, 45.0, "x").unwrap();
        let e = Ubodt::estimate(&g, 45.0, 10_000).unwrap();
        assert_eq!(e.rows as usize, ub.n_rows());
        assert!((e.bytes - ub.memory_bytes() as f64).abs() / (ub.memory_bytes() as f64) < 0.05);
        let s = Ubodt::estimate(&g, 45.0, 8).unwrap();
        assert_eq!(s.sampled, 8);
        assert!((s.rows / ub.n_rows() as f64 - 1.0).abs() < 0.5);
    }

    #[test]
    fn save_load_round_trip_and_errors() {
        let g = lattice(5, 5, 10.0);
        let ub = Ubodt::build(&g, 30.0, "net-a").unwrap();
        let dir = tmpdir("rt");
        let f = dir.join("u.bin");
        ub.save(&f).unwrap();
        let back = Ubodt::load(&f, &g, Some("net-a"), Some(30.0)).unwrap();
        assert_eq!(bytes(&back), bytes(&ub));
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
        for cut in [0, 5, 20, 5000, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&f, &bytes[..cut.min(bytes.len() - 1)]).unwrap();
            let e = Ubodt::load(&f, &g, None, None).unwrap_err();
            assert_eq!(e.kind, ErrorKind::Format, "cut at {cut}: {e}");
        }
        // A bit flip anywhere (header, rows, offsets, ranks, checksums) is caught on load.
        for i in [
            30,
            200,
            HEADER_LEN + 3,
            HEADER_LEN + 700,
            bytes.len() - 20,
            bytes.len() - 1,
        ] {
            let mut bad = bytes.clone();
            bad[i] ^= 0x40;
            std::fs::write(&f, &bad).unwrap();
            let e = Ubodt::load(&f, &g, None, None).unwrap_err();
            assert_eq!(e.kind, ErrorKind::Format, "flip at {i}: {e}");
            assert!(e.message.contains("corrupt"), "{e}");
        }
        let mut zeroed = bytes.clone();
        zeroed[HEADER_LEN..].fill(0);
        std::fs::write(&f, &zeroed).unwrap();
        assert!(Ubodt::load(&f, &g, None, None).is_err());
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
    fn a_large_table_samples_chunks_on_load_and_verify_reads_all() {
        let g = lattice(12, 12, 10.0);
        let ub = Ubodt::build(&g, 80.0, "x").unwrap();
        let l = ub.layout;
        assert!(l.blocks_len > FULL_VERIFY_BYTES && l.n_hashes > 2 * SAMPLED_CHUNKS);
        let sampled: Vec<u64> = (0..SAMPLED_CHUNKS)
            .map(|i| i * (l.n_hashes - 1) / (SAMPLED_CHUNKS - 1))
            .collect();
        let skipped = (0..l.n_hashes).find(|i| !sampled.contains(i)).unwrap();
        let dir = tmpdir("sample");
        let f = dir.join("u.bin");
        let good = bytes(&ub);
        for (chunk, caught_on_load) in [(sampled[3], true), (skipped, false)] {
            let mut bad = good.clone();
            bad[HEADER_LEN + (chunk * CHUNK_BYTES) as usize + 5] ^= 1;
            std::fs::write(&f, &bad).unwrap();
            match Ubodt::load(&f, &g, None, None) {
                Err(e) => {
                    assert!(caught_on_load, "{e}");
                    assert!(e.message.contains(&format!("chunk {chunk}")), "{e}");
                }
                Ok(back) => {
                    assert!(!caught_on_load);
                    let e = back.verify().unwrap_err();
                    assert!(e.message.contains(&format!("chunk {chunk}")), "{e}");
                }
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rejects_bad_delta() {
        let g = lattice(2, 2, 1.0);
        assert!(Ubodt::build(&g, f64::NAN, "x").is_err());
        assert!(Ubodt::build(&g, -1.0, "x").is_err());
        assert!(OnDemand::new(&g, -1.0).is_err());
        assert!(Ubodt::estimate(&g, f64::INFINITY, 4).is_err());
    }
}
