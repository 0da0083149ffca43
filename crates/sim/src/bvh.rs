//! A binary bounding-volume hierarchy over triangles, built with the binned
//! surface-area heuristic, laid out for the packet raycaster: nodes in one
//! array with siblings adjacent, triangles reordered into leaf order with
//! their edges precomputed.

use glam::Vec3;

/// Leaf size the builder stops at regardless of cost.
const MIN_LEAF: usize = 2;
/// Largest leaf the builder makes when the heuristic would stop earlier.
const MAX_LEAF: usize = 8;
/// Depth cap, so traversal stacks have a fixed size.
pub(crate) const MAX_DEPTH: usize = 48;
/// SAH bins per axis.
const BINS: usize = 16;
/// Cost of one node visit relative to one triangle test.
const TRAVERSAL_COST: f32 = 1.0;
/// How far each triangle's box reaches past its corners, relative to the
/// triangle's size and distance from the origin; see [`padding`].
const PAD_REL: f32 = 1e-5;

/// The margin by which a triangle's box is widened on every side. The
/// triangle test accepts hits slightly outside a triangle (its barycentric
/// slack, a millionth of the edges), and the box test rounds its slab
/// distances at the ulps of the coordinates. A box that reaches past both
/// holds every hit the triangle test accepts, so whether a ray finds a hit
/// does not depend on which boxes the traversal happens to open.
fn padding(c: &[Vec3; 3]) -> f32 {
    let size = (c[1] - c[0]).length() + (c[2] - c[0]).length();
    let far = c[0].abs().max(c[1].abs()).max(c[2].abs()).max_element();
    PAD_REL * (size + far + 1.0)
}

/// One node. Interior: `count == 0`, children at `first` and `first + 1`,
/// `axis` is the split axis. Leaf: triangles `first .. first + count` of
/// [`Bvh::tris`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct Node {
    pub min: [f32; 3],
    pub max: [f32; 3],
    pub first: u32,
    pub count: u32,
    pub axis: u32,
}

/// A triangle ready for intersection: first corner and two edges.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Tri {
    pub v0: [f32; 3],
    pub e1: [f32; 3],
    pub e2: [f32; 3],
    /// Index of the triangle in the scene.
    pub id: u32,
}

/// The hierarchy.
#[derive(Clone, Debug)]
pub(crate) struct Bvh {
    pub nodes: Vec<Node>,
    pub tris: Vec<Tri>,
}

impl Bvh {
    /// Levels below the root to the deepest leaf (0 for a lone root).
    pub fn depth(&self) -> usize {
        let mut deepest = 0;
        let mut stack = vec![(0usize, 0usize)];
        while let Some((ni, d)) = stack.pop() {
            let Some(n) = self.nodes.get(ni) else {
                continue;
            };
            deepest = deepest.max(d);
            if n.count == 0 {
                let l = n.first as usize;
                stack.extend([(l, d + 1), (l + 1, d + 1)]);
            }
        }
        deepest
    }
}

#[derive(Clone, Copy)]
struct Bin {
    min: Vec3,
    max: Vec3,
    count: usize,
}

impl Bin {
    const EMPTY: Bin = Bin {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
        count: 0,
    };
    fn area(&self) -> f32 {
        if self.count == 0 {
            return 0.0;
        }
        let d = self.max - self.min;
        d.x * d.y + d.y * d.z + d.z * d.x
    }
    fn merge(&mut self, o: &Bin) {
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
        self.count += o.count;
    }
}

impl Bvh {
    /// Builds over the triangles `corners[i]`.
    pub fn build(corners: &[[Vec3; 3]]) -> Bvh {
        let n = corners.len();
        let mut lo = Vec::with_capacity(n);
        let mut hi = Vec::with_capacity(n);
        let mut centre = Vec::with_capacity(n);
        for c in corners {
            let a = c[0].min(c[1]).min(c[2]);
            let b = c[0].max(c[1]).max(c[2]);
            let pad = Vec3::splat(padding(c));
            lo.push(a - pad);
            hi.push(b + pad);
            centre.push((a + b) * 0.5);
        }
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut nodes = Vec::with_capacity(2 * n.max(1));
        nodes.push(Node {
            min: [0.0; 3],
            max: [0.0; 3],
            first: 0,
            count: 0,
            axis: 0,
        });
        // (node index, range start, range end, depth)
        let mut work = vec![(0usize, 0usize, n, 0usize)];
        while let Some((ni, start, end, depth)) = work.pop() {
            let ids = &mut order[start..end];
            let mut bmin = Vec3::splat(f32::INFINITY);
            let mut bmax = Vec3::splat(f32::NEG_INFINITY);
            let mut cmin = Vec3::splat(f32::INFINITY);
            let mut cmax = Vec3::splat(f32::NEG_INFINITY);
            for &i in ids.iter() {
                bmin = bmin.min(lo[i as usize]);
                bmax = bmax.max(hi[i as usize]);
                cmin = cmin.min(centre[i as usize]);
                cmax = cmax.max(centre[i as usize]);
            }
            nodes[ni].min = bmin.to_array();
            nodes[ni].max = bmax.to_array();
            let count = end - start;
            let leaf = |nodes: &mut Vec<Node>| {
                nodes[ni].first = start as u32;
                nodes[ni].count = count as u32;
            };
            if count <= MIN_LEAF || depth >= MAX_DEPTH {
                leaf(&mut nodes);
                continue;
            }
            // Binned SAH over all three axes.
            let extent = cmax - cmin;
            let mut best = (f32::INFINITY, 0usize, 0usize);
            for axis in 0..3 {
                if extent[axis] <= 0.0 {
                    continue;
                }
                let scale = BINS as f32 / extent[axis];
                let mut bins = [Bin::EMPTY; BINS];
                for &i in ids.iter() {
                    let b =
                        (((centre[i as usize][axis] - cmin[axis]) * scale) as usize).min(BINS - 1);
                    let bin = &mut bins[b];
                    bin.min = bin.min.min(lo[i as usize]);
                    bin.max = bin.max.max(hi[i as usize]);
                    bin.count += 1;
                }
                let mut right = [0.0f32; BINS];
                let mut acc = Bin::EMPTY;
                for b in (1..BINS).rev() {
                    acc.merge(&bins[b]);
                    right[b] = acc.area() * acc.count as f32;
                }
                let mut acc = Bin::EMPTY;
                for b in 0..BINS - 1 {
                    acc.merge(&bins[b]);
                    let cost = acc.area() * acc.count as f32 + right[b + 1];
                    if acc.count > 0 && acc.count < count && cost < best.0 {
                        best = (cost, axis, b + 1);
                    }
                }
            }
            let d = bmax - bmin;
            let parent_area = (d.x * d.y + d.y * d.z + d.z * d.x).max(f32::MIN_POSITIVE);
            let split_cost = TRAVERSAL_COST + best.0 / parent_area;
            let (mid, axis) =
                if best.0.is_finite() && (split_cost < count as f32 || count > MAX_LEAF) {
                    let (_, axis, bin) = best;
                    let scale = BINS as f32 / extent[axis];
                    let mut m = 0;
                    for k in 0..ids.len() {
                        let c = centre[ids[k] as usize][axis];
                        if ((((c - cmin[axis]) * scale) as usize).min(BINS - 1)) < bin {
                            ids.swap(k, m);
                            m += 1;
                        }
                    }
                    (m, axis)
                } else if count > MAX_LEAF {
                    // No useful split (all centres coincide): halve by index.
                    (count / 2, extent.max_position())
                } else {
                    leaf(&mut nodes);
                    continue;
                };
            let left = nodes.len();
            nodes[ni].first = left as u32;
            nodes[ni].count = 0;
            nodes[ni].axis = axis as u32;
            let blank = nodes[ni];
            nodes.push(blank);
            nodes.push(blank);
            work.push((left + 1, start + mid, end, depth + 1));
            work.push((left, start, start + mid, depth + 1));
        }
        let tris = order
            .iter()
            .map(|&i| {
                let [a, b, c] = corners[i as usize];
                Tri {
                    v0: a.to_array(),
                    e1: (b - a).to_array(),
                    e2: (c - a).to_array(),
                    id: i,
                }
            })
            .collect();
        Bvh { nodes, tris }
    }
}
