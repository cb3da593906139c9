//! roadpred-core: the pure-Rust heart of roadpred.
//!
//! It holds the directed road-segment graph (successor and predecessor lists in CSR form),
//! a spatial index over segment polylines, and (in later modules) the UBODT and the Fast Map
//! Matching HMM. Nothing in this crate knows about Python: the `roadpred-py` crate converts
//! types and errors at the boundary.
//!
//! ```
//! use roadpred_core::graph::{Graph, GraphInput};
//! // Two segments 0 -> 1 -> 2 on a straight line, 10 m each.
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
//! assert_eq!(g.successors(0), &[1]);
//! let idx = roadpred_core::spatial::SegmentIndex::new(&g);
//! let c = idx.nearest(&g, [15.0, 3.0], 1, 50.0);
//! assert_eq!(c[0].edge, 1);
//! ```

pub mod error;
pub mod fmm;
pub mod graph;
pub mod online;
pub mod route_cost;
pub mod spatial;
#[cfg(test)]
mod testutil;
pub mod turn_route;
pub mod ubodt;

pub use error::{Error, ErrorKind, Result};
