//! Test fixtures shared by the unit tests of several modules.

use crate::graph::{Graph, GraphInput};

/// A `w` x `h` lattice of two-way streets with `step` m blocks.
pub fn lattice(w: u32, h: u32, step: f64) -> Graph {
    let mut u = Vec::new();
    let mut v = Vec::new();
    let mut xy = Vec::new();
    let mut off = vec![0u32];
    let mut len = Vec::new();
    let pos = |n: u32| [(n % w) as f64 * step, (n / w) as f64 * step];
    for i in 0..h {
        for j in 0..w {
            let a = i * w + j;
            let mut add = |a: u32, b: u32| {
                for (s, t) in [(a, b), (b, a)] {
                    u.push(s);
                    v.push(t);
                    xy.push(pos(s));
                    xy.push(pos(t));
                    off.push(xy.len() as u32);
                    len.push(step);
                }
            };
            if j + 1 < w {
                add(a, a + 1);
            }
            if i + 1 < h {
                add(a, a + w);
            }
        }
    }
    Graph::new(GraphInput {
        n_nodes: w * h,
        u,
        v,
        length_m: len,
        geom_offsets: off,
        xy,
        drop_uturns: false,
    })
    .unwrap()
}
