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

/// A small xorshift generator: tests are reproducible without a dependency.
pub struct Rng(pub u64);

impl Rng {
    /// Uniform in `[0, 1)`.
    pub fn f(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A random road network on a jittered `w` x `h` grid (`step` m): each street is kept with
/// probability 0.8, two-way or one-way (either direction), and is up to 30 % longer than the
/// straight line between its ends (curved roads), so shortest paths are not unique by symmetry.
pub fn random_network(w: u32, h: u32, step: f64, rng: &mut Rng) -> Graph {
    let pos: Vec<[f64; 2]> = (0..w * h)
        .map(|n| {
            [
                ((n % w) as f64 + 0.3 * (rng.f() - 0.5)) * step,
                ((n / w) as f64 + 0.3 * (rng.f() - 0.5)) * step,
            ]
        })
        .collect();
    let (mut u, mut v, mut xy, mut off, mut len) = (vec![], vec![], vec![], vec![0u32], vec![]);
    for a in 0..w * h {
        let right = (a % w + 1 < w).then_some(a + 1);
        let up = (a / w + 1 < h).then_some(a + w);
        for b in [right, up].into_iter().flatten() {
            if rng.f() < 0.2 {
                continue;
            }
            let r = rng.f();
            let dirs: &[(u32, u32)] = if r < 0.6 {
                &[(a, b), (b, a)]
            } else if r < 0.8 {
                &[(a, b)]
            } else {
                &[(b, a)]
            };
            let (pa, pb) = (pos[a as usize], pos[b as usize]);
            let straight = ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2)).sqrt();
            let l = straight * (1.0 + 0.3 * rng.f());
            for &(s, t) in dirs {
                u.push(s);
                v.push(t);
                xy.push(pos[s as usize]);
                xy.push(pos[t as usize]);
                off.push(xy.len() as u32);
                len.push(l);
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
