//! Procedural houses: seeded, deterministic multi-room layouts with doors,
//! a corridor (large family), furniture boxes and coloured surfaces.
//!
//! The plan is laid out on an integer grid of 5 cm cells, and the only
//! floating-point work is exact-enough arithmetic (+, -, x, / and no libm
//! functions), with our own [`SplitMix64`] generator, so the same seed gives
//! the same bytes on every machine and every dependency version.
//!
//! Layout: a rectangular footprint is split recursively (binary space
//! partition) into rooms; the large family first cuts a corridor through the
//! middle. Rooms that share a wall long enough for a door form a graph; a
//! random spanning tree of it, plus a few extra edges for loops, gets doors,
//! so every room is reachable. Furniture stands against walls, away from
//! doors, and a piece that would cut a room off is dropped (checked by a
//! flood fill with the agent's radius).

use std::path::Path;

use glam::Vec3;

use crate::floorplan::{extrude_into, OccupancyGrid, Palette};
use crate::scene::{MeshBuilder, Scene, SceneError};

/// Cell size of the plan, metres.
const CELL: f32 = 0.05;
/// Wall height, metres.
const WALL_H: f32 = 2.5;
/// Agent radius the connectivity check uses, cells (0.18 m plus slack).
const AGENT_R_CELLS: i64 = 5;

/// A small, deterministic generator (SplitMix64, Steele et al. 2014).
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// Seeds the generator.
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` with 24 random bits (exact in f32).
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in `[lo, hi]` (inclusive).
    pub fn int(&mut self, lo: i64, hi: i64) -> i64 {
        if hi <= lo {
            return lo;
        }
        lo + (self.next_u64() % (hi - lo + 1) as u64) as i64
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f32) -> bool {
        self.unit() < p
    }
}

/// House size family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    /// Gibson-like: about 30-150 m2, 2-7 rooms.
    Small,
    /// MP3D-like: about 150-600 m2, a corridor and many rooms.
    Large,
    /// Buildings wider than the default 25.6 m map, as MP3D's large
    /// floors: about 700-1400 m2, 45-80 m long, a corridor along the long
    /// side and rooms on both sides of it.
    Wide,
    /// Gibson-like as `Small` (40-150 m2), furnished through the
    /// interiors: islands, tables, sofas and shelves away from the walls,
    /// and partitions that turn rooms into L shapes with occluded pockets,
    /// so that a look from the doorway no longer sees a whole room.
    Furnished,
}

impl Family {
    /// `small`, `large` or `furnished`.
    pub fn name(self) -> &'static str {
        match self {
            Family::Small => "small",
            Family::Large => "large",
            Family::Furnished => "furnished",
            Family::Wide => "wide",
        }
    }
}

/// An axis-aligned rectangle of plan cells `[x0, x1) x [z0, z1)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rect {
    /// First column.
    pub x0: i64,
    /// First row.
    pub z0: i64,
    /// One past the last column.
    pub x1: i64,
    /// One past the last row.
    pub z1: i64,
}

impl Rect {
    fn w(&self) -> i64 {
        self.x1 - self.x0
    }
    fn d(&self) -> i64 {
        self.z1 - self.z0
    }
    /// Area in m2.
    pub fn area_m2(&self) -> f32 {
        (self.w() * self.d()) as f32 * CELL * CELL
    }
    /// Centre in world metres `(x, z)`.
    pub fn centre(&self) -> (f32, f32) {
        (
            (self.x0 + self.x1) as f32 * 0.5 * CELL,
            (self.z0 + self.z1) as f32 * 0.5 * CELL,
        )
    }
}

/// A generated house.
#[derive(Clone, Debug)]
pub struct House {
    /// The scene (floor at y = 0).
    pub scene: Scene,
    /// Room interiors (free floor inside the walls), plan cells; the corridor
    /// of a large house is room 0.
    pub rooms: Vec<Rect>,
    /// Doors as (room a, room b).
    pub doors: Vec<(usize, usize)>,
    /// Footprint area, m2.
    pub footprint_m2: f32,
}

fn pastel(rng: &mut SplitMix64) -> [u8; 3] {
    [0, 1, 2].map(|_| rng.int(150, 235) as u8)
}

fn wood_or_tile(rng: &mut SplitMix64) -> [u8; 3] {
    if rng.chance(0.5) {
        [
            rng.int(110, 170) as u8,
            rng.int(75, 115) as u8,
            rng.int(40, 70) as u8,
        ]
    } else {
        let g = rng.int(120, 200) as u8;
        [g, g, (g as i64 - rng.int(0, 20)) as u8]
    }
}

fn split(rng: &mut SplitMix64, r: Rect, max_area_cells: i64, min_side: i64, out: &mut Vec<Rect>) {
    let can_x = r.w() >= 2 * min_side;
    let can_z = r.d() >= 2 * min_side;
    if r.w() * r.d() <= max_area_cells || !(can_x || can_z) {
        out.push(r);
        return;
    }
    let along_x = if can_x && can_z {
        r.w() >= r.d()
    } else {
        can_x
    };
    if along_x {
        let s = rng.int(
            r.x0 + min_side.max(r.w() * 35 / 100),
            r.x1 - min_side.max(r.w() * 35 / 100),
        );
        split(rng, Rect { x1: s, ..r }, max_area_cells, min_side, out);
        split(rng, Rect { x0: s, ..r }, max_area_cells, min_side, out);
    } else {
        let s = rng.int(
            r.z0 + min_side.max(r.d() * 35 / 100),
            r.z1 - min_side.max(r.d() * 35 / 100),
        );
        split(rng, Rect { z1: s, ..r }, max_area_cells, min_side, out);
        split(rng, Rect { z0: s, ..r }, max_area_cells, min_side, out);
    }
}

/// The shared wall of two rectangles (boundaries in plan cells), if any:
/// `(vertical, position, from, to)`.
fn shared_wall(a: &Rect, b: &Rect) -> Option<(bool, i64, i64, i64)> {
    if a.x1 == b.x0 || b.x1 == a.x0 {
        let x = if a.x1 == b.x0 { a.x1 } else { a.x0 };
        let (lo, hi) = (a.z0.max(b.z0), a.z1.min(b.z1));
        (hi > lo).then_some((true, x, lo, hi))
    } else if a.z1 == b.z0 || b.z1 == a.z0 {
        let z = if a.z1 == b.z0 { a.z1 } else { a.z0 };
        let (lo, hi) = (a.x0.max(b.x0), a.x1.min(b.x1));
        (hi > lo).then_some((false, z, lo, hi))
    } else {
        None
    }
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// Generates house `seed` of a family.
pub fn generate(family: Family, seed: u64) -> Result<House, SceneError> {
    let origin = format!("procgen-{}-{seed}", family.name());
    let mut rng = SplitMix64::new(
        seed ^ match family {
            Family::Large => 0x5EED_1A46E,
            Family::Small => 0x5EED_5A11,
            Family::Furnished => 0x5EED_F0F0,
            Family::Wide => 0x5EED_01DE,
        },
    );
    let m = |x: f32| (x / CELL).round() as i64;
    let (area, max_room, min_side) = match family {
        Family::Small => (rng.range(35.0, 140.0), rng.range(9.0, 20.0), m(2.2)),
        Family::Large => (rng.range(170.0, 560.0), rng.range(14.0, 32.0), m(2.6)),
        Family::Furnished => (rng.range(40.0, 150.0), rng.range(10.0, 22.0), m(2.6)),
        Family::Wide => (rng.range(700.0, 1400.0), rng.range(20.0, 48.0), m(3.0)),
    };
    let aspect = if family == Family::Wide {
        rng.range(3.0, 4.5)
    } else {
        rng.range(1.0, 1.8)
    };
    // w = sqrt(area * aspect) without libm: Newton's method, fixed steps.
    let target = area * aspect;
    let mut w = target.max(1.0);
    for _ in 0..30 {
        w = 0.5 * (w + target / w);
    }
    let (fw, fd) = (m(w), m(area / w));
    let footprint = Rect {
        x0: 0,
        z0: 0,
        x1: fw,
        z1: fd,
    };
    let max_area_cells = (max_room / (CELL * CELL)) as i64;
    let mut rooms = Vec::new();
    let corridor_family = matches!(family, Family::Large | Family::Wide);
    if corridor_family {
        // A corridor across the long side, rooms on both sides of it.
        let cw = m(rng.range(1.4, 1.9));
        let horizontal = fw >= fd;
        let (lo, hi) = if horizontal {
            (fd * 2 / 5, fd * 3 / 5)
        } else {
            (fw * 2 / 5, fw * 3 / 5)
        };
        let c0 = rng.int(lo, hi - cw);
        let corridor = if horizontal {
            Rect {
                z0: c0,
                z1: c0 + cw,
                ..footprint
            }
        } else {
            Rect {
                x0: c0,
                x1: c0 + cw,
                ..footprint
            }
        };
        rooms.push(corridor);
        let (side_a, side_b) = if horizontal {
            (
                Rect {
                    z1: c0,
                    ..footprint
                },
                Rect {
                    z0: c0 + cw,
                    ..footprint
                },
            )
        } else {
            (
                Rect {
                    x1: c0,
                    ..footprint
                },
                Rect {
                    x0: c0 + cw,
                    ..footprint
                },
            )
        };
        split(&mut rng, side_a, max_area_cells, min_side, &mut rooms);
        split(&mut rng, side_b, max_area_cells, min_side, &mut rooms);
    } else {
        split(&mut rng, footprint, max_area_cells, min_side, &mut rooms);
    }
    let n = rooms.len();
    // Doors: spanning tree over the adjacency graph, plus some loops.
    let door_w = m(if corridor_family { 1.0 } else { 0.9 });
    let mut edges = Vec::new();
    for a in 0..n {
        for b in a + 1..n {
            if let Some(w) = shared_wall(&rooms[a], &rooms[b]) {
                if w.3 - w.2 >= door_w + 2 * m(0.3) {
                    edges.push((a, b, w));
                }
            }
        }
    }
    for i in (1..edges.len()).rev() {
        let j = rng.int(0, i as i64) as usize;
        edges.swap(i, j);
    }
    let mut parent: Vec<usize> = (0..n).collect();
    let mut doors = Vec::new();
    let mut door_cells = Vec::new(); // (vertical, position, from, to)
    for &(a, b, (vertical, pos, lo, hi)) in &edges {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        let loop_edge = ra == rb;
        if loop_edge && !rng.chance(0.2) {
            continue;
        }
        parent[ra] = rb;
        let s = rng.int(lo + m(0.3), hi - m(0.3) - door_w);
        doors.push((a, b));
        door_cells.push((vertical, pos, s, s + door_w));
    }
    if (1..n).any(|i| find(&mut parent, i) != find(&mut parent, 0)) {
        return Err(SceneError::parse(
            Path::new(&origin),
            "generated rooms are not connected (a room shares no wall long enough for a door)",
        ));
    }
    // The plan grid: a margin of solid cells, walls 2 cells thick between rooms.
    let pad = 4i64;
    let (cols, rows) = ((fw + 2 * pad) as usize, (fd + 2 * pad) as usize);
    let mut solid = vec![true; rows * cols];
    let mut label = vec![0u16; rows * cols];
    let idx = |x: i64, z: i64| (z + pad) as usize * cols + (x + pad) as usize;
    for (k, r) in rooms.iter().enumerate() {
        for z in r.z0 + 1..r.z1 - 1 {
            for x in r.x0 + 1..r.x1 - 1 {
                solid[idx(x, z)] = false;
                label[idx(x, z)] = k as u16 + 1;
            }
        }
    }
    let interior = |r: &Rect| Rect {
        x0: r.x0 + 1,
        z0: r.z0 + 1,
        x1: r.x1 - 1,
        z1: r.z1 - 1,
    };
    for &(vertical, pos, s, e) in &door_cells {
        for t in s..e {
            for d in [-1, 0] {
                let (x, z) = if vertical { (pos + d, t) } else { (t, pos + d) };
                solid[idx(x, z)] = false;
            }
        }
    }
    let mut palette = Palette {
        walls: vec![[200, 200, 200]],
        floor: [120, 100, 80],
        ceiling: [238, 236, 232],
    };
    let floors: Vec<[u8; 3]> = (0..n)
        .map(|_| {
            palette.walls.push(pastel(&mut rng));
            wood_or_tile(&mut rng)
        })
        .collect();
    // Furniture against walls, away from doors; the corridor stays empty.
    let heights = [0.45f32, 0.75, 0.9, 1.8];
    let plan = Plan {
        rows,
        cols,
        pad,
        rooms: &rooms,
        door_clear: m(1.0),
        door_side: m(0.3),
    };
    let mut furniture: Vec<(Rect, f32, [u8; 3])> = Vec::new();
    let mut blocked = solid.clone();
    for (k, room) in rooms.iter().enumerate() {
        if corridor_family && k == 0 {
            continue;
        }
        let inner = interior(room);
        let pieces = rng.int(0, if room.area_m2() > 12.0 { 3 } else { 2 });
        let mut placed = 0;
        for _ in 0..pieces * 3 {
            if placed >= pieces {
                break;
            }
            let (len, dep) = (m(rng.range(0.4, 1.6)), m(rng.range(0.4, 0.8)));
            let side = rng.int(0, 3);
            let along_x = side < 2;
            let span = if along_x { inner.w() } else { inner.d() };
            if span < len + 2 || (if along_x { inner.d() } else { inner.w() }) < dep + m(1.2) {
                continue;
            }
            let s = rng.int(0, span - len);
            let f = match side {
                0 => Rect {
                    x0: inner.x0 + s,
                    x1: inner.x0 + s + len,
                    z0: inner.z0,
                    z1: inner.z0 + dep,
                },
                1 => Rect {
                    x0: inner.x0 + s,
                    x1: inner.x0 + s + len,
                    z0: inner.z1 - dep,
                    z1: inner.z1,
                },
                2 => Rect {
                    z0: inner.z0 + s,
                    z1: inner.z0 + s + len,
                    x0: inner.x0,
                    x1: inner.x0 + dep,
                },
                _ => Rect {
                    z0: inner.z0 + s,
                    z1: inner.z0 + s + len,
                    x0: inner.x1 - dep,
                    x1: inner.x1,
                },
            };
            // Keep 1 m clear of every door and 0.6 m from other furniture.
            let Some(trial) = place(&f, m(0.6), &plan, &door_cells, &furniture, &blocked) else {
                continue;
            };
            blocked = trial;
            placed += 1;
            let h = heights[rng.int(0, heights.len() as i64 - 1) as usize];
            furniture.push((f, h, pastel(&mut rng).map(|c| c / 2 + 40)));
        }
    }
    if family == Family::Furnished {
        for room in &rooms {
            let inner = interior(room);
            let area = room.area_m2();
            if area < 6.0 {
                continue;
            }
            // A partition from one wall partway across: an L-shaped room
            // with a pocket the doorway does not see.
            if area >= 10.0 && rng.chance(0.6) {
                let along_z = rng.chance(0.5);
                let (span, across) = if along_z {
                    (inner.d(), inner.w())
                } else {
                    (inner.w(), inner.d())
                };
                let len = (span as f32 * rng.range(0.4, 0.65)) as i64;
                let at = (across as f32 * rng.range(0.35, 0.65)) as i64;
                let t = m(0.12).max(2);
                let from_low = rng.chance(0.5);
                let (lo, hi) = if from_low {
                    (0, len)
                } else {
                    (span - len, span)
                };
                let f = if along_z {
                    Rect {
                        x0: inner.x0 + at,
                        x1: inner.x0 + at + t,
                        z0: inner.z0 + lo,
                        z1: inner.z0 + hi,
                    }
                } else {
                    Rect {
                        z0: inner.z0 + at,
                        z1: inner.z0 + at + t,
                        x0: inner.x0 + lo,
                        x1: inner.x0 + hi,
                    }
                };
                if let Some(trial) = place(&f, m(0.6), &plan, &door_cells, &furniture, &blocked) {
                    blocked = trial;
                    furniture.push((f, WALL_H, palette.walls[0]));
                }
            }
            // Islands, tables, sofas and shelves, 0.8 m or more from the
            // walls so that the agent can walk round them.
            let pieces = rng.int(1, if area > 14.0 { 3 } else { 2 });
            let mut placed = 0;
            for _ in 0..pieces * 4 {
                if placed >= pieces {
                    break;
                }
                let (len, dep) = (m(rng.range(0.6, 2.0)), m(rng.range(0.5, 1.2)));
                let (fw, fd) = if rng.chance(0.5) {
                    (len, dep)
                } else {
                    (dep, len)
                };
                let room_in = Rect {
                    x0: inner.x0 + m(0.8),
                    x1: inner.x1 - m(0.8) - fw,
                    z0: inner.z0 + m(0.8),
                    z1: inner.z1 - m(0.8) - fd,
                };
                if room_in.x1 <= room_in.x0 || room_in.z1 <= room_in.z0 {
                    continue;
                }
                let (x, z) = (
                    rng.int(room_in.x0, room_in.x1),
                    rng.int(room_in.z0, room_in.z1),
                );
                let f = Rect {
                    x0: x,
                    x1: x + fw,
                    z0: z,
                    z1: z + fd,
                };
                let Some(trial) = place(&f, m(0.7), &plan, &door_cells, &furniture, &blocked)
                else {
                    continue;
                };
                blocked = trial;
                placed += 1;
                let h = heights[rng.int(0, heights.len() as i64 - 1) as usize];
                furniture.push((f, h, pastel(&mut rng).map(|c| c / 2 + 40)));
            }
        }
    }
    if !connected(&blocked, rows, cols, &rooms, pad) {
        return Err(SceneError::parse(
            Path::new(&origin),
            "generated house is not connected",
        ));
    }
    let grid = OccupancyGrid {
        rows,
        cols,
        cell_m: CELL,
        x0: -(pad as f32) * CELL,
        z0: -(pad as f32) * CELL,
        solid,
        label: Some(label),
    };
    let mut mesh = MeshBuilder::default();
    extrude_into(&grid, WALL_H, &palette, false, &mut mesh);
    let w = |c: i64| c as f32 * CELL;
    for (k, r) in rooms.iter().enumerate() {
        let i = interior(r);
        mesh.horizontal(0.0, (w(i.x0), w(i.z0)), (w(i.x1), w(i.z1)), floors[k]);
    }
    for (&(vertical, pos, s, e), &(a, _)) in door_cells.iter().zip(&doors) {
        let (p0, p1) = if vertical {
            ((w(pos - 1), w(s)), (w(pos + 1), w(e)))
        } else {
            ((w(s), w(pos - 1)), (w(e), w(pos + 1)))
        };
        mesh.horizontal(0.0, p0, p1, floors[a]);
    }
    for (f, h, c) in &furniture {
        mesh.cuboid(
            Vec3::new(w(f.x0), 0.0, w(f.z0)),
            Vec3::new(w(f.x1), *h, w(f.z1)),
            *c,
        );
    }
    let scene = mesh
        .build(Path::new(&origin))?
        .with_floor_y(0.0)
        .with_name(origin.clone());
    Ok(House {
        scene,
        rooms: rooms.iter().map(interior).collect(),
        doors,
        footprint_m2: footprint.area_m2(),
    })
}

/// The plan grid's layout, for placing furniture.
struct Plan<'a> {
    rows: usize,
    cols: usize,
    pad: i64,
    rooms: &'a [Rect],
    /// Clearance in front of a door and beside it, cells.
    door_clear: i64,
    door_side: i64,
}

/// `blocked` with `f` added, when `f` keeps clear of every door, `gap`
/// cells from other furniture, and leaves every room reachable; `None`
/// otherwise.
fn place(
    f: &Rect,
    gap: i64,
    plan: &Plan<'_>,
    door_cells: &[(bool, i64, i64, i64)],
    furniture: &[(Rect, f32, [u8; 3])],
    blocked: &[bool],
) -> Option<Vec<bool>> {
    let (c, s) = (plan.door_clear, plan.door_side);
    let near_door = door_cells.iter().any(|&(vertical, pos, ds, de)| {
        let (dx0, dx1, dz0, dz1) = if vertical {
            (pos - c, pos + c, ds - s, de + s)
        } else {
            (ds - s, de + s, pos - c, pos + c)
        };
        f.x0 < dx1 && f.x1 > dx0 && f.z0 < dz1 && f.z1 > dz0
    });
    let crowded = furniture.iter().any(|(o, _, _)| {
        f.x0 < o.x1 + gap && f.x1 > o.x0 - gap && f.z0 < o.z1 + gap && f.z1 > o.z0 - gap
    });
    if near_door || crowded {
        return None;
    }
    let mut trial = blocked.to_vec();
    for z in f.z0..f.z1 {
        for x in f.x0..f.x1 {
            trial[(z + plan.pad) as usize * plan.cols + (x + plan.pad) as usize] = true;
        }
    }
    connected(&trial, plan.rows, plan.cols, plan.rooms, plan.pad).then_some(trial)
}

/// Every room's centre region reachable from room 0 for a disk agent of
/// [`AGENT_R_CELLS`]: blocked cells are grown by the radius (square), then a
/// 4-connected flood fill.
fn connected(blocked: &[bool], rows: usize, cols: usize, rooms: &[Rect], pad: i64) -> bool {
    let r = AGENT_R_CELLS;
    // Grow blocked cells (square structuring element; conservative).
    let mut grown = blocked.to_vec();
    let mut tmp = blocked.to_vec();
    for z in 0..rows {
        for x in 0..cols {
            let lo = x.saturating_sub(r as usize);
            let hi = (x + r as usize).min(cols - 1);
            tmp[z * cols + x] = blocked[z * cols + lo..=z * cols + hi].iter().any(|&b| b);
        }
    }
    for z in 0..rows {
        for x in 0..cols {
            let lo = z.saturating_sub(r as usize);
            let hi = (z + r as usize).min(rows - 1);
            grown[z * cols + x] = (lo..=hi).any(|zz| tmp[zz * cols + x]);
        }
    }
    // Seed: a free cell of room 0.
    let free_in = |room: &Rect| -> Option<usize> {
        for z in room.z0..room.z1 {
            for x in room.x0..room.x1 {
                let i = (z + pad) as usize * cols + (x + pad) as usize;
                if !grown[i] {
                    return Some(i);
                }
            }
        }
        None
    };
    let Some(seed) = free_in(&rooms[0]) else {
        return false;
    };
    let mut seen = vec![false; rows * cols];
    let mut stack = vec![seed];
    seen[seed] = true;
    while let Some(i) = stack.pop() {
        let (z, x) = (i / cols, i % cols);
        for j in [i.wrapping_sub(cols), i + cols, i.wrapping_sub(1), i + 1] {
            let ok = j < rows * cols && (j % cols).abs_diff(x) + (j / cols).abs_diff(z) == 1;
            if ok && !grown[j] && !seen[j] {
                seen[j] = true;
                stack.push(j);
            }
        }
    }
    rooms.iter().all(|room| {
        (room.z0..room.z1).any(|z| {
            (room.x0..room.x1).any(|x| seen[(z + pad) as usize * cols + (x + pad) as usize])
        })
    })
}
