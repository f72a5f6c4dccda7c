//! The rasterizer: the scene as a stack of convex planar polygons painted
//! back to front, span by span, with analytic edge coverage.
//!
//! Every surface of a world is a convex polygon on a plane: the wall, each
//! decal (clipped to the wall), the floor (a square 10^5 m across), the
//! occluder's visible faces; the backdrop is everything else. A polygon's
//! image is found by homogeneous rasterization (Olano and Greer, 1997): each
//! edge and the camera centre span a plane, and a pixel sees the polygon
//! when its ray is on the inner side of every one of them, which in the
//! image is a linear function of (u, v). No clipping against the near plane
//! is needed, and per row a polygon is one interval of pixels: the pixels
//! whose whole square is inside (painted opaque) and, at its ends, the edge
//! pixels, blended with what lies behind by the exact area of the pixel
//! square inside each edge (the box filter; a corner multiplies the two
//! edges' areas). A pixel wholly covered by a polygon in front is not shaded
//! for the polygons behind it.
//!
//! Within a span, a plane's point under pixel u of the row is
//! `(a + b u) / (c + d u)` in each of its two coordinates (a homography), so
//! a pixel costs one reciprocal, a few multiply-adds, the mip level from the
//! same quantities, the light (a square root and a division), and one
//! bilinear texture lookup. The per-pixel arithmetic runs over fixed-size
//! batches so that it vectorizes; only the texture lookups are scalar.
//!
//! Two polygons that share an edge would let the background leak through
//! it if both were anti-aliased there (the coverages are not exclusive), so
//! such an edge is anti-aliased in the front polygon only and pushed out by
//! 1.5 px in the one behind (the wall's foot under the floor, an occluder
//! face under its neighbour).
//!
//! What it shades per pixel is the reference ray caster's model, computed
//! in f32 instead of f64: the same surfaces, texture coordinates, mip level
//! rule, filter, light and hotspot, so away from edges the two agree to a
//! grey level or so (a pixel at a mip level boundary may pick the other
//! level). Poses it does not handle (behind the wall, under the floor,
//! inside the occluder, an occluder touching the wall or the floor) go to
//! the reference ([`Scene::new`] returns `None`).

use nalgebra::{Isometry3, Point3, Vector3};

use super::{RenderConfig, MAX_DECALS};
use crate::plant::texture::{fast_log2, int_of, Filter, Floor, NativeFloor, PortableFloor, Texture, SAMPLE_BATCH};
use crate::plant::world::World;

/// Pixels shaded per batch.
const CHUNK: usize = SAMPLE_BATCH;
/// Edges per polygon: a quadrilateral's four, the occluder's silhouette
/// up to six.
const MAX_EDGES: usize = 6;
/// Backdrop, wall, decals, floor, three occluder faces.
const MAX_LAYERS: usize = MAX_DECALS + 6;
/// Half the side of the floor's square, m: the floor is an infinite plane
/// in the reference; at 10^5 m its far edge is 0.01 px from the horizon.
const FLOOR_EXTENT: f64 = 1e5;
/// How far an edge that is not anti-aliased is pushed out, px.
const EXTEND_PX: f64 = 1.5;

/// One edge of a polygon's image: `e(u, v) = a u + b v + c` is the signed
/// distance in pixels from the pixel centre (u, v) to the edge, positive
/// inside.
#[derive(Clone, Copy, Default)]
struct Edge {
    a: f64,
    b: f64,
    c: f64,
    /// Half the pixel square's extent across the edge: the square is wholly
    /// inside when `e >= h`, wholly outside when `e <= -h`.
    h: f64,
    /// The larger and smaller of |a|, |b|, for the coverage.
    p: f64,
    q: f64,
}

impl Edge {
    /// The edge through camera-frame points `qa`, `qb`, oriented so that
    /// `inner` (a point of the polygon) is inside; `None` when it does not
    /// constrain the image (`Some(None)`), or hides the polygon entirely
    /// (`None`).
    fn through(cam: &Intrinsics, qa: &Vector3<f64>, qb: &Vector3<f64>, inner: &Vector3<f64>) -> Option<Option<Edge>> {
        let mut n = qa.cross(qb);
        let scale = qa.norm() * qb.norm();
        if n.norm() <= 1e-12 * scale {
            // The camera is on the edge's line: the other edges bound it.
            return Some(None);
        }
        if n.dot(inner) < 0.0 {
            n = -n;
        }
        let a = n.x / cam.fx;
        let b = n.y / cam.fy;
        let g = a.hypot(b);
        if g <= 1e-12 * n.norm() {
            // The edge's plane is the camera's z = 0 plane: it keeps every
            // pixel or none.
            return if n.z > 0.0 { Some(None) } else { None };
        }
        let c = n.z - a * cam.cx - b * cam.cy;
        let (a, b, c) = (a / g, b / g, c / g);
        let (p, q) = (a.abs().max(b.abs()), a.abs().min(b.abs()));
        Some(Some(Edge {
            a,
            b,
            c,
            h: 0.5 * (p + q),
            p,
            q,
        }))
    }

    /// The share of the pixel square on the inner side, for a signed
    /// distance `e` of its centre: exact for a straight edge (a trapezoid or
    /// a triangle), monotonic in `e`.
    #[inline(always)]
    fn coverage(&self, e: f64) -> f64 {
        let (p, q) = (self.p, self.q);
        let h1 = 0.5 * (p - q);
        if e >= self.h {
            1.0
        } else if e <= -self.h {
            0.0
        } else if e.abs() <= h1 {
            0.5 + e / p
        } else if e < 0.0 {
            let s = self.h + e;
            s * s / (2.0 * p * q)
        } else {
            let s = self.h - e;
            1.0 - s * s / (2.0 * p * q)
        }
    }
}

/// A plane `{ p[axis] = coord }`; points on it are (s, t) along the other
/// two axes `s_axis < t_axis`.
#[derive(Clone, Copy)]
struct Plane {
    axis: usize,
    coord: f64,
    s_axis: usize,
    t_axis: usize,
    /// max(0, n . (light - p)) with n the outward normal (constant on a
    /// plane, as in the reference's light factor).
    n_dot_l: f32,
}

impl Plane {
    fn new(axis: usize, coord: f64, normal_sign: f64, light: &Point3<f64>) -> Self {
        let (s_axis, t_axis) = match axis {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        Self {
            axis,
            coord,
            s_axis,
            t_axis,
            n_dot_l: ((normal_sign * (light[axis] - coord)) as f32).max(0.0),
        }
    }

    fn point(&self, s: f64, t: f64) -> Point3<f64> {
        let mut p = Point3::origin();
        p[self.axis] = self.coord;
        p[self.s_axis] = s;
        p[self.t_axis] = t;
        p
    }
}

/// Texture coordinates from plane coordinates: `u = su s + ou`,
/// `v = sv t + ov`, wrapped to [0, 1) when the texture tiles.
#[derive(Clone, Copy)]
struct TexMap {
    su: f32,
    ou: f32,
    sv: f32,
    ov: f32,
    tiled: bool,
    /// log2(texels per metre) of level 0.
    lod_bias: f32,
}

#[derive(Clone, Copy)]
enum Paint<'a> {
    Backdrop,
    Textured {
        texture: &'a Texture,
        map: TexMap,
        tint: [f32; 3],
        /// Whether the specular hotspot adds to it (the wall and its decals).
        spot: bool,
    },
    /// The occluder: its silhouette is the layer; inside it each pixel is
    /// shared among the visible faces ([`Scene::faces`]) by their exact
    /// coverage, so that the faces' common edges are anti-aliased without
    /// the background leaking through them.
    Occluder([f32; 3]),
}

/// A face of the occluder that looks at the camera.
#[derive(Clone, Copy)]
struct Face {
    plane: Plane,
    edges: [Edge; 4],
    edge_count: usize,
}

impl Face {
    #[inline]
    fn coverage(&self, u: f64, v: f64) -> f64 {
        coverage(&self.edges[..self.edge_count], u, v)
    }
}

/// One polygon of the stack.
#[derive(Clone, Copy)]
struct Layer<'a> {
    edges: [Edge; MAX_EDGES],
    edge_count: usize,
    /// Rows it may touch, inclusive.
    rows: (usize, usize),
    plane: Option<Plane>,
    paint: Paint<'a>,
}

impl Layer<'_> {
    /// Its columns in row `v`: (extent first, extent last, interior first,
    /// interior last); the interior (whole pixel squares inside) may be
    /// empty; `None` when the row misses it.
    #[inline]
    fn span(&self, v: f64, last_col: f64) -> Option<(i32, i32, i32, i32)> {
        let (mut elo, mut ehi, mut ilo, mut ihi) = (0.0f64, last_col, 0.0f64, last_col);
        for e in &self.edges[..self.edge_count] {
            let k = e.b * v + e.c;
            if e.a.abs() < 1e-12 {
                if k <= -e.h {
                    return None;
                }
                if k < e.h {
                    ilo = f64::INFINITY;
                }
                continue;
            }
            let x_ext = (-e.h - k) / e.a;
            let x_int = (e.h - k) / e.a;
            if e.a > 0.0 {
                elo = elo.max(x_ext);
                ilo = ilo.max(x_int);
            } else {
                ehi = ehi.min(x_ext);
                ihi = ihi.min(x_int);
            }
        }
        if elo.is_nan() || ehi.is_nan() || elo > ehi {
            return None;
        }
        let (e0, e1) = (elo.ceil() as i32, ehi.floor() as i32);
        if e0 > e1 {
            return None;
        }
        let (i0, i1) = if ilo <= ihi {
            (ilo.ceil() as i32, ihi.floor() as i32)
        } else {
            (i32::MAX, i32::MIN)
        };
        Some((e0, e1, i0, i1))
    }

    /// The pixel's area inside, for pixel centre (u, v).
    #[inline(always)]
    fn coverage(&self, u: f64, v: f64) -> f32 {
        coverage(&self.edges[..self.edge_count], u, v) as f32
    }
}

/// The area of the pixel square centred on (u, v) inside all `edges`:
/// the exact formula of [`Edge::coverage`] where one edge crosses the
/// pixel, the square clipped by each edge where more do (a corner).
#[inline(always)]
fn coverage(edges: &[Edge], u: f64, v: f64) -> f64 {
    let mut crossing = 0;
    let mut c = 1.0;
    for e in edges {
        let d = e.a * u + e.b * v + e.c;
        if d <= -e.h {
            return 0.0;
        }
        if d < e.h {
            c *= e.coverage(d);
            crossing += 1;
        }
    }
    if crossing < 2 {
        return c;
    }
    // Clip the square (centred on the origin) by each crossing edge.
    let mut poly = [(0.0f64, 0.0f64); 4 + MAX_EDGES];
    poly[..4].copy_from_slice(&[(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]);
    let mut len = 4;
    let mut next = [(0.0f64, 0.0f64); 4 + MAX_EDGES];
    for e in edges {
        let d = e.a * u + e.b * v + e.c;
        if d <= -e.h || d >= e.h {
            continue;
        }
        let f = |p: (f64, f64)| d + e.a * p.0 + e.b * p.1;
        let mut n = 0;
        for i in 0..len {
            let (p, q) = (poly[i], poly[(i + 1) % len]);
            let (fp, fq) = (f(p), f(q));
            if fp >= 0.0 && n < next.len() {
                next[n] = p;
                n += 1;
            }
            if (fp >= 0.0) != (fq >= 0.0) && n < next.len() {
                let t = fp / (fp - fq);
                next[n] = (p.0 + t * (q.0 - p.0), p.1 + t * (q.1 - p.1));
                n += 1;
            }
        }
        poly[..n].copy_from_slice(&next[..n]);
        len = n;
        if len < 3 {
            return 0.0;
        }
    }
    let mut area2 = 0.0;
    for i in 0..len {
        let (p, q) = (poly[i], poly[(i + 1) % len]);
        area2 += p.0 * q.1 - q.0 * p.1;
    }
    (0.5 * area2).clamp(0.0, 1.0)
}

/// The camera's intrinsics as the rasterizer needs them.
#[derive(Clone, Copy)]
struct Intrinsics {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    width: usize,
    height: usize,
}

/// Everything per frame: the layers in paint order and the constants.
pub(super) struct Scene<'a> {
    layers: [Layer<'a>; MAX_LAYERS],
    layer_count: usize,
    cam: Intrinsics,
    origin: Point3<f64>,
    /// Camera x, y, z axes in the world.
    axes: [Vector3<f64>; 3],
    light: [f32; 3],
    ambient: f32,
    diffuse: f32,
    attenuation: f32,
    /// Specular hotspot on the wall: (x, z, 1 / (2 sigma^2), intensity).
    spot: Option<(f32, f32, f32, f32)>,
    backdrop: [[f32; 3]; 2],
    /// The occluder's faces that look at the camera.
    faces: [Option<Face>; 3],
    config: &'a RenderConfig,
    /// 1 / focal length (mean of fx and fy).
    inv_focal: f64,
}

const EMPTY_LAYER: Layer<'static> = Layer {
    edges: [Edge {
        a: 0.0,
        b: 0.0,
        c: 0.0,
        h: 0.0,
        p: 0.0,
        q: 0.0,
    }; MAX_EDGES],
    edge_count: 0,
    rows: (0, 0),
    plane: None,
    paint: Paint::Backdrop,
};

fn log2_density(texels: u32, metres: f64) -> f32 {
    super::reference::log2_density(texels, metres)
}

impl<'a> Scene<'a> {
    /// The frame's layers, or `None` for a pose the rasterizer leaves to
    /// the reference (see the module's documentation).
    pub(super) fn new(world: &'a World, config: &'a RenderConfig, w_t_c: &Isometry3<f64>, time: f64) -> Option<Self> {
        let origin = Point3::from(w_t_c.translation.vector);
        let wall = &world.wall;
        if !(origin.y < 0.0 && origin.z > 0.0 && wall.half_width > 0.0 && wall.height > 0.0) {
            return None;
        }
        let cam = &config.camera;
        let intr = Intrinsics {
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            width: cam.width as usize,
            height: cam.height as usize,
        };
        let rot = w_t_c.rotation.to_rotation_matrix();
        let r = rot.matrix();
        let axes = [
            r.column(0).into_owned(),
            r.column(1).into_owned(),
            r.column(2).into_owned(),
        ];
        let light = world.lighting.light_at(time);
        let occluder = world.occluder.map(|o| {
            let (lo, hi) = o.bounds_at(time);
            (lo, hi, o.color)
        });
        if let Some((lo, hi, _)) = &occluder {
            let outside = (0..3).any(|i| origin[i] < lo[i] || origin[i] > hi[i]);
            if !(outside && hi.y < 0.0 && lo.z > 0.0) {
                return None;
            }
        }
        let spot = world.lighting.specular.and_then(|s| {
            let mirror = Point3::new(light.x, -light.y, light.z);
            let d = mirror - origin;
            if d.y > 1e-9 && s.sigma > 0.0 {
                let t = -origin.y / d.y;
                let p = origin + d * t;
                Some((
                    p.x as f32,
                    p.z as f32,
                    (1.0 / (2.0 * s.sigma * s.sigma)) as f32,
                    s.intensity,
                ))
            } else {
                None
            }
        });
        let mut scene = Scene {
            layers: [EMPTY_LAYER; MAX_LAYERS],
            layer_count: 0,
            cam: intr,
            origin,
            axes,
            light: [light.x as f32, light.y as f32, light.z as f32],
            ambient: world.lighting.ambient,
            diffuse: world.lighting.diffuse,
            attenuation: world.lighting.attenuation,
            spot,
            backdrop: world.backdrop,
            faces: [None; 3],
            config,
            inv_focal: 2.0 / (cam.fx + cam.fy),
        };
        let to_camera = |p: &Point3<f64>| w_t_c.inverse_transform_point(p).coords;

        // The backdrop: every pixel.
        scene.push(Layer {
            rows: (0, intr.height.saturating_sub(1)),
            ..EMPTY_LAYER
        });

        // The wall; its foot is covered by the floor's anti-aliased edge.
        let wall_plane = Plane::new(1, 0.0, -1.0, &light);
        let (hw, hh) = (wall.half_width, wall.height);
        let inv_tile = 1.0 / wall.tile_metres;
        let wall_map = TexMap {
            su: inv_tile as f32,
            ou: (wall.tile_offset[0] * inv_tile) as f32,
            sv: -inv_tile as f32,
            ov: ((wall.height + wall.tile_offset[1]) * inv_tile) as f32,
            tiled: true,
            lod_bias: log2_density(wall.texture.width(), wall.tile_metres),
        };
        scene.push_polygon(
            &to_camera,
            wall_plane,
            [(-hw, 0.0), (hw, 0.0), (hw, hh), (-hw, hh)],
            [true, false, false, false],
            Paint::Textured {
                texture: &wall.texture,
                map: wall_map,
                tint: wall.tint,
                spot: true,
            },
        );

        // Decals, the first on top (the reference takes the first that
        // contains the hit point), clipped to the wall.
        for d in world.decals.iter().take(MAX_DECALS).rev() {
            let (x0, x1) = (d.center[0] - d.size[0] / 2.0, d.center[0] + d.size[0] / 2.0);
            let (z0, z1) = (d.center[1] - d.size[1] / 2.0, d.center[1] + d.size[1] / 2.0);
            let (cx0, cx1, cz0, cz1) = (x0.max(-hw), x1.min(hw), z0.max(0.0), z1.min(hh));
            if !(cx0 < cx1 && cz0 < cz1) {
                continue;
            }
            let inv_w = 1.0 / d.size[0].max(1e-9);
            let inv_h = 1.0 / d.size[1].max(1e-9);
            let map = TexMap {
                su: inv_w as f32,
                ou: (-x0 * inv_w) as f32,
                sv: -inv_h as f32,
                ov: (z1 * inv_h) as f32,
                tiled: false,
                lod_bias: log2_density(d.texture.width(), d.size[0]),
            };
            scene.push_polygon(
                &to_camera,
                wall_plane,
                [(cx0, cz0), (cx1, cz0), (cx1, cz1), (cx0, cz1)],
                [false; 4],
                Paint::Textured {
                    texture: &d.texture,
                    map,
                    tint: [1.0; 3],
                    spot: true,
                },
            );
        }

        // The floor in front of the wall.
        let floor = &world.floor;
        let inv_tile = 1.0 / floor.tile_metres;
        let r = FLOOR_EXTENT;
        scene.push_polygon(
            &to_camera,
            Plane::new(2, 0.0, 1.0, &light),
            [(-r, -r), (r, -r), (r, 0.0), (-r, 0.0)],
            [false; 4],
            Paint::Textured {
                texture: &floor.texture,
                map: TexMap {
                    su: inv_tile as f32,
                    ou: 0.0,
                    sv: inv_tile as f32,
                    ov: 0.0,
                    tiled: true,
                    lod_bias: log2_density(floor.texture.width(), floor.tile_metres),
                },
                tint: floor.tint,
                spot: false,
            },
        );

        // The occluder: the faces that look at the camera (one per axis at
        // most), and as the layer their silhouette, the faces' edges that
        // no other visible face shares.
        if let Some((lo, hi, color)) = occluder {
            let side = |i: usize| -> Option<bool> {
                if origin[i] > hi[i] {
                    Some(true)
                } else if origin[i] < lo[i] {
                    Some(false)
                } else {
                    None
                }
            };
            let visible = [side(0), side(1), side(2)];
            let mut layer = Layer {
                paint: Paint::Occluder(color),
                ..EMPTY_LAYER
            };
            let mut corners_seen = [Vector3::zeros(); 12];
            let mut corner_count = 0;
            for axis in 0..3 {
                let Some(positive) = visible[axis] else {
                    continue;
                };
                let plane = Plane::new(
                    axis,
                    if positive { hi[axis] } else { lo[axis] },
                    if positive { 1.0 } else { -1.0 },
                    &light,
                );
                let (s, t) = (plane.s_axis, plane.t_axis);
                let corners = [(lo[s], lo[t]), (hi[s], lo[t]), (hi[s], hi[t]), (lo[s], hi[t])];
                // The faces beyond edges t = lo, s = hi, t = hi, s = lo.
                let neighbours = [(t, false), (s, true), (t, true), (s, false)];
                let q = corners.map(|(s, t)| to_camera(&plane.point(s, t)));
                let Some(edges) = scene.quad_edges(&q) else {
                    continue;
                };
                let mut face = Face {
                    plane,
                    edges: [EMPTY_LAYER.edges[0]; 4],
                    edge_count: 0,
                };
                for (e, (b, pos)) in edges.iter().zip(neighbours) {
                    let Some(e) = e else {
                        continue;
                    };
                    face.edges[face.edge_count] = *e;
                    face.edge_count += 1;
                    if visible[b] != Some(pos) && layer.edge_count < MAX_EDGES {
                        layer.edges[layer.edge_count] = *e;
                        layer.edge_count += 1;
                    }
                }
                scene.faces[axis] = Some(face);
                for p in q {
                    corners_seen[corner_count] = p;
                    corner_count += 1;
                }
            }
            if corner_count > 0 {
                layer.rows = scene.rows_of(&corners_seen[..corner_count]);
                if layer.rows.0 <= layer.rows.1 {
                    scene.push(layer);
                }
            }
        }
        Some(scene)
    }

    fn push(&mut self, layer: Layer<'a>) {
        if self.layer_count < MAX_LAYERS {
            self.layers[self.layer_count] = layer;
            self.layer_count += 1;
        }
    }

    /// The rows a polygon with camera-frame corners `q` may touch (all when
    /// one is behind the camera; an empty range, first > last, when it is
    /// above or below the image).
    fn rows_of(&self, q: &[Vector3<f64>]) -> (usize, usize) {
        let last_row = self.cam.height.saturating_sub(1);
        if !q.iter().all(|p| p.z > 1e-9) {
            return (0, last_row);
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in q {
            let v = self.cam.fy * p.y / p.z + self.cam.cy;
            lo = lo.min(v);
            hi = hi.max(v);
        }
        let margin = EXTEND_PX + 2.0;
        if hi + margin < 0.0 || lo - margin > last_row as f64 {
            return (1, 0);
        }
        (
            (lo - margin).floor().max(0.0) as usize,
            ((hi + margin).ceil().max(0.0) as usize).min(last_row),
        )
    }

    /// The image edges of the quadrilateral with camera-frame corners `q`
    /// (edge i from corner i to corner i + 1; `None` for one that does not
    /// constrain the image), or `None` when none of it is seen.
    fn quad_edges(&self, q: &[Vector3<f64>; 4]) -> Option<[Option<Edge>; 4]> {
        let inner = (q[0] + q[1] + q[2] + q[3]) / 4.0;
        let mut edges = [None; 4];
        for (i, e) in edges.iter_mut().enumerate() {
            *e = Edge::through(&self.cam, &q[i], &q[(i + 1) % 4], &inner)?;
        }
        Some(edges)
    }

    /// Adds the quadrilateral with plane coordinates `corners`, its edge i
    /// (from corner i to corner i + 1) pushed out instead of anti-aliased
    /// where `extend[i]`.
    fn push_polygon(
        &mut self,
        to_camera: &impl Fn(&Point3<f64>) -> Vector3<f64>,
        plane: Plane,
        corners: [(f64, f64); 4],
        extend: [bool; 4],
        paint: Paint<'a>,
    ) {
        let q = corners.map(|(s, t)| to_camera(&plane.point(s, t)));
        let Some(edges) = self.quad_edges(&q) else {
            return;
        };
        let mut layer = Layer {
            plane: Some(plane),
            paint,
            ..EMPTY_LAYER
        };
        let extended = edges.iter().zip(extend).filter_map(|(e, x)| {
            e.map(|mut e| {
                if x {
                    e.c += EXTEND_PX;
                }
                e
            })
        });
        for e in extended {
            if layer.edge_count < MAX_EDGES {
                layer.edges[layer.edge_count] = e;
                layer.edge_count += 1;
            }
        }
        layer.rows = self.rows_of(&q);
        if layer.rows.0 > layer.rows.1 {
            return;
        }
        self.push(layer);
    }

    /// Shades rows `first_row..` into `lines` (whole rows of RGB8): with
    /// AVX2 where the CPU has it (the same arithmetic, so the same image,
    /// in wider vectors than the baseline x86-64 target's SSE2).
    pub(super) fn shade_rows(&self, first_row: usize, lines: &mut [u8]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.shade_rows_avx2(first_row, lines) };
            return;
        }
        self.shade_rows_with::<PortableFloor>(first_row, lines);
    }

    /// [`Scene::shade_rows`] compiled for AVX2.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn shade_rows_avx2(&self, first_row: usize, lines: &mut [u8]) {
        self.shade_rows_with::<NativeFloor>(first_row, lines);
    }

    /// [`Scene::shade_rows`] with floors taken by `F` (the rounding
    /// instruction where the code is compiled for AVX2).
    #[inline(always)]
    fn shade_rows_with<F: Floor>(&self, first_row: usize, lines: &mut [u8]) {
        let width = self.cam.width;
        if width == 0 {
            return;
        }
        let last_col = (width - 1) as f64;
        let n = self.layer_count;
        let mut spans = [None; MAX_LAYERS];
        let mut scratch = Scratch::new();
        for (i, line) in lines.chunks_exact_mut(width * 3).enumerate() {
            let row = first_row + i;
            let v = row as f64;
            for (span, layer) in spans.iter_mut().zip(&self.layers[..n]) {
                *span = if row >= layer.rows.0 && row <= layer.rows.1 {
                    layer.span(v, last_col)
                } else {
                    None
                };
            }
            let ray = RowRay::new(self, v);
            for j in 0..n {
                let Some((e0, e1, i0, i1)) = spans[j] else {
                    continue;
                };
                // What of the extent no layer in front covers wholly.
                let mut pieces = Pieces::new(e0, e1);
                for (i0f, i1f) in spans[j + 1..n].iter().flatten().map(|s| (s.2, s.3)) {
                    pieces.subtract(i0f, i1f);
                }
                for &(a, b) in pieces.as_slice() {
                    // Edge pixels, interior, edge pixels.
                    let parts = if i0 <= i1 {
                        [
                            (a, b.min(i0 - 1), false),
                            (a.max(i0), b.min(i1), true),
                            (a.max(i1 + 1), b, false),
                        ]
                    } else {
                        [(a, b, false), (1, 0, false), (1, 0, false)]
                    };
                    for (x0, x1, opaque) in parts {
                        if x0 <= x1 {
                            self.paint_span::<F>(
                                &self.layers[j],
                                &ray,
                                v,
                                x0 as usize,
                                x1 as usize,
                                opaque,
                                line,
                                &mut scratch,
                            );
                        }
                    }
                }
            }
        }
    }

    /// Shades columns `x0..=x1` of one layer in the row and writes them
    /// (`opaque`) or blends them by their coverage.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn paint_span<F: Floor>(
        &self,
        layer: &Layer<'_>,
        ray: &RowRay,
        v: f64,
        x0: usize,
        x1: usize,
        opaque: bool,
        line: &mut [u8],
        scratch: &mut Scratch,
    ) {
        let mut start = x0;
        while start <= x1 {
            let count = (x1 + 1 - start).min(CHUNK);
            self.shade_chunk::<F>(layer, ray, v, start, count, scratch);
            let Some(px) = line.get_mut(start * 3..(start + count) * 3) else {
                return;
            };
            let [r, g, b] = &scratch.rgb;
            let (r, g, b) = (&r[..count], &g[..count], &b[..count]);
            if count == 0 {
                return;
            }
            if opaque {
                let px = &mut px[..3 * count];
                for i in 0..count {
                    px[3 * i] = quantize_fast::<F>(r[i]);
                    px[3 * i + 1] = quantize_fast::<F>(g[i]);
                    px[3 * i + 2] = quantize_fast::<F>(b[i]);
                }
            } else {
                for (i, p) in px.chunks_exact_mut(3).enumerate() {
                    let cov = layer.coverage((start + i) as f64, v);
                    for (dst, src) in p.iter_mut().zip([r[i], g[i], b[i]]) {
                        let old = *dst as f32;
                        *dst = quantize_fast::<F>(old + cov * (src.clamp(0.0, 255.0) - old));
                    }
                }
            }
            start += count;
        }
    }

    /// Colours of `count` (at most `CHUNK`) pixels of the row from column
    /// `start` into `scratch.rgb[..count]`.
    #[inline(always)]
    fn shade_chunk<F: Floor>(
        &self,
        layer: &Layer<'_>,
        ray: &RowRay,
        v: f64,
        start: usize,
        count: usize,
        scratch: &mut Scratch,
    ) {
        let n = count.min(CHUNK);
        let Scratch {
            u,
            s,
            t,
            r: rr,
            k,
            tu,
            tv,
            lod,
            add,
            rgb: [cr, cg, cb],
        } = scratch;
        let (u, s, t, rr, k, tu, tv, lod, add) = (
            &mut u[..n],
            &mut s[..n],
            &mut t[..n],
            &mut rr[..n],
            &mut k[..n],
            &mut tu[..n],
            &mut tv[..n],
            &mut lod[..n],
            &mut add[..n],
        );
        let (cr, cg, cb) = (&mut cr[..n], &mut cg[..n], &mut cb[..n]);
        let first = start as f32;
        for (x, &i) in u.iter_mut().zip(IOTA.iter()) {
            *x = first + i;
        }
        if let Paint::Occluder(color) = layer.paint {
            self.shade_occluder(ray, v, start, color, [cr, cg, cb]);
            return;
        }
        let Some(plane) = &layer.plane else {
            // The backdrop: horizon to zenith by the ray's elevation.
            let [h, z] = self.backdrop;
            let ((d0, du), (n0, n1, n2)) = (ray.dz, ray.norm2);
            for i in 0..n {
                let x = u[i];
                let n2x = n0 + x * (n1 + x * n2);
                let up = ((d0 + du * x) / n2x.max(1e-24).sqrt()).clamp(0.0, 1.0);
                cr[i] = h[0] + (z[0] - h[0]) * up;
                cg[i] = h[1] + (z[1] - h[1]) * up;
                cb[i] = h[2] + (z[2] - h[2]) * up;
            }
            return;
        };
        let pr = PlaneRow::new(self, plane, ray);
        for i in 0..n {
            let r = 1.0 / (pr.den.0 + pr.den.1 * u[i]);
            rr[i] = r;
            s[i] = (pr.s.0 + pr.s.1 * u[i]) * r;
            t[i] = (pr.t.0 + pr.t.1 * u[i]) * r;
        }
        // Light: ambient + diffuse * cos / (distance (1 + k distance^2)).
        let (la, ls, lt) = (
            self.light[plane.axis] - plane.coord as f32,
            self.light[plane.s_axis],
            self.light[plane.t_axis],
        );
        let dk = self.diffuse * plane.n_dot_l;
        for i in 0..n {
            let (ds, dt) = (ls - s[i], lt - t[i]);
            let d2 = la * la + ds * ds + dt * dt;
            k[i] = self.ambient + dk / (d2.sqrt().max(1e-6) * (1.0 + self.attenuation * d2));
        }
        match layer.paint {
            Paint::Textured {
                texture,
                map,
                tint,
                spot,
            } => {
                for i in 0..n {
                    tu[i] = map.su * s[i] + map.ou;
                    tv[i] = map.sv * t[i] + map.ov;
                }
                if map.tiled {
                    // frac(), vectorizable: the same values.
                    for i in 0..n {
                        tu[i] -= F::floor(tu[i]);
                        tv[i] -= F::floor(tv[i]);
                    }
                }
                if self.config.mipmaps {
                    let (q0, q1, q2) = pr.footprint;
                    for i in 0..n {
                        let fp = (q0 + u[i] * (q1 + u[i] * q2)) * rr[i] * rr[i];
                        lod[i] = fast_log2(fp) + map.lod_bias;
                    }
                } else {
                    lod.fill(f32::NEG_INFINITY);
                }
                match (spot, self.spot) {
                    (true, Some((sx, sz, inv2s2, intensity))) => {
                        for i in 0..n {
                            let (dx, dz) = (s[i] - sx, t[i] - sz);
                            let e = (dx * dx + dz * dz) * inv2s2;
                            add[i] = if e < 12.0 { intensity * exp_neg::<F>(e) } else { 0.0 };
                        }
                    }
                    _ => add.fill(0.0),
                }
                let filter = self.config.filter;
                if filter == Filter::Bilinear {
                    texture.sample_bilinear_batch::<F>(tu, tv, lod, [&mut *cr, &mut *cg, &mut *cb]);
                } else {
                    for i in 0..n {
                        [cr[i], cg[i], cb[i]] = texture.sample(tu[i], tv[i], lod[i], filter);
                    }
                }
                for i in 0..n {
                    let kk = k[i];
                    cr[i] = cr[i] * tint[0] * kk + add[i];
                    cg[i] = cg[i] * tint[1] * kk + add[i];
                    cb[i] = cb[i] * tint[2] * kk + add[i];
                }
            }
            Paint::Backdrop | Paint::Occluder(_) => {}
        }
    }

    /// The occluder's pixels `start..` of the row (as many as `out` holds):
    /// each face's lit colour at the pixel, weighted by the face's share of
    /// the pixel (one face, except along the faces' common edges).
    fn shade_occluder(&self, ray: &RowRay, v: f64, start: usize, color: [f32; 3], out: [&mut [f32]; 3]) {
        let [cr, cg, cb] = out;
        let o = &self.origin;
        for (i, ((r, g), b)) in cr.iter_mut().zip(cg.iter_mut()).zip(cb.iter_mut()).enumerate() {
            let u = (start + i) as f64;
            let d = ray.d0 + ray.du * u;
            let (mut k_sum, mut w_sum) = (0.0f64, 0.0f64);
            for face in self.faces.iter().flatten() {
                let w = face.coverage(u, v);
                let pl = &face.plane;
                if w <= 0.0 || d[pl.axis].abs() < 1e-12 {
                    continue;
                }
                let t = (pl.coord - o[pl.axis]) / d[pl.axis];
                let p = o + d * t;
                k_sum += w * self.light_factor(pl, p[pl.s_axis] as f32, p[pl.t_axis] as f32) as f64;
                w_sum += w;
            }
            let k = if w_sum > 0.0 {
                (k_sum / w_sum) as f32
            } else {
                self.ambient
            };
            (*r, *g, *b) = (color[0] * k, color[1] * k, color[2] * k);
        }
    }

    /// The light factor at plane coordinates (s, t): ambient + diffuse
    /// * cos / (distance (1 + k distance^2)).
    #[inline(always)]
    fn light_factor(&self, plane: &Plane, s: f32, t: f32) -> f32 {
        let la = self.light[plane.axis] - plane.coord as f32;
        let (ds, dt) = (self.light[plane.s_axis] - s, self.light[plane.t_axis] - t);
        let d2 = la * la + ds * ds + dt * dt;
        self.ambient + self.diffuse * plane.n_dot_l / (d2.sqrt().max(1e-6) * (1.0 + self.attenuation * d2))
    }
}

/// Per-thread buffers for one batch of pixels (kept across batches so a
/// short span does not pay for clearing them).
struct Scratch {
    u: [f32; CHUNK],
    s: [f32; CHUNK],
    t: [f32; CHUNK],
    r: [f32; CHUNK],
    k: [f32; CHUNK],
    tu: [f32; CHUNK],
    tv: [f32; CHUNK],
    lod: [f32; CHUNK],
    add: [f32; CHUNK],
    /// Colours, one array per channel (R, G, B).
    rgb: [[f32; CHUNK]; 3],
}

impl Scratch {
    fn new() -> Self {
        Self {
            u: [0.0; CHUNK],
            s: [0.0; CHUNK],
            t: [0.0; CHUNK],
            r: [0.0; CHUNK],
            k: [0.0; CHUNK],
            tu: [0.0; CHUNK],
            tv: [0.0; CHUNK],
            lod: [0.0; CHUNK],
            add: [0.0; CHUNK],
            rgb: [[0.0; CHUNK]; 3],
        }
    }
}

/// The world ray through pixel (u, v) of one row, `d(u) = d0 + u du`
/// (camera z = 1), and what the backdrop needs of it.
struct RowRay {
    d0: Vector3<f64>,
    du: Vector3<f64>,
    /// World z of the ray: (at u = 0, per pixel).
    dz: (f32, f32),
    /// |d|^2 = n0 + n1 u + n2 u^2.
    norm2: (f32, f32, f32),
}

impl RowRay {
    fn new(scene: &Scene<'_>, v: f64) -> Self {
        let cam = &scene.cam;
        let [c0, c1, c2] = &scene.axes;
        let du = c0 / cam.fx;
        let d0 = c2 + c1 * ((v - cam.cy) / cam.fy) - c0 * (cam.cx / cam.fx);
        Self {
            d0,
            du,
            dz: (d0.z as f32, du.z as f32),
            norm2: (
                d0.norm_squared() as f32,
                (2.0 * d0.dot(&du)) as f32,
                du.norm_squared() as f32,
            ),
        }
    }
}

/// A plane's homography along one row: plane coordinates
/// `s = (s.0 + s.1 u) / (den.0 + den.1 u)` (and t), and the mip footprint
/// numerator (m per pixel is `footprint(u) / den(u)^2`).
struct PlaneRow {
    den: (f32, f32),
    s: (f32, f32),
    t: (f32, f32),
    footprint: (f32, f32, f32),
}

impl PlaneRow {
    fn new(scene: &Scene<'_>, plane: &Plane, ray: &RowRay) -> Self {
        let o = &scene.origin;
        let (a, sa, ta) = (plane.axis, plane.s_axis, plane.t_axis);
        let h = plane.coord - o[a];
        let (d0, du) = (&ray.d0, &ray.du);
        // p = o + d (h / d_a)  =>  p_s = (o_s d_a + h d_s) / d_a.
        let num = |i: usize| ((o[i] * d0[a] + h * d0[i]) as f32, (o[i] * du[a] + h * du[i]) as f32);
        let k = h.abs() * scene.inv_focal;
        Self {
            den: (d0[a] as f32, du[a] as f32),
            s: num(sa),
            t: num(ta),
            footprint: (
                (k * d0.norm_squared()) as f32,
                (k * 2.0 * d0.dot(du)) as f32,
                (k * du.norm_squared()) as f32,
            ),
        }
    }
}

/// Up to one more piece than layers: an interval minus intervals.
struct Pieces {
    items: [(i32, i32); MAX_LAYERS + 1],
    len: usize,
}

impl Pieces {
    fn new(a: i32, b: i32) -> Self {
        let mut items = [(0, 0); MAX_LAYERS + 1];
        items[0] = (a, b);
        Self { items, len: 1 }
    }

    fn as_slice(&self) -> &[(i32, i32)] {
        &self.items[..self.len]
    }

    /// Removes `[lo, hi]` (empty when lo > hi).
    fn subtract(&mut self, lo: i32, hi: i32) {
        if lo > hi {
            return;
        }
        let mut i = 0;
        while i < self.len {
            let (a, b) = self.items[i];
            if hi < a || lo > b {
                i += 1;
                continue;
            }
            let left = (a, lo.saturating_sub(1));
            let right = (hi.saturating_add(1), b);
            match (left.0 <= left.1, right.0 <= right.1) {
                (true, true) => {
                    self.items[i] = left;
                    if self.len < self.items.len() {
                        self.items[self.len] = right;
                        self.len += 1;
                    }
                    i += 1;
                }
                (true, false) => {
                    self.items[i] = left;
                    i += 1;
                }
                (false, true) => {
                    self.items[i] = right;
                    i += 1;
                }
                (false, false) => {
                    self.len -= 1;
                    self.items[i] = self.items[self.len];
                }
            }
        }
    }
}

/// `super::quantize` (the same values) in float arithmetic that vectorizes.
#[inline(always)]
#[allow(clippy::manual_clamp)] // max/min turn NaN into 0, as `as u8` does; clamp keeps NaN
fn quantize_fast<F: Floor>(v: f32) -> u8 {
    int_of(F::floor((v + 0.5).max(0.0).min(255.0))) as u8
}

/// 0, 1, 2, ... as f32: pixel offsets within a batch.
const IOTA: [f32; CHUNK] = {
    let mut a = [0.0f32; CHUNK];
    let mut i = 0;
    while i < CHUNK {
        a[i] = i as f32;
        i += 1;
    }
    a
};

/// exp(-e) for e in [0, 12] without a libm call (relative error ~3e-6):
/// 2^y with y = -e log2(ℯ) split into an integer and a remainder in
/// [-0.5, 0.5], the remainder by its Taylor series.
#[inline(always)]
fn exp_neg<F: Floor>(e: f32) -> f32 {
    let y = (-e * std::f32::consts::LOG2_E).max(-100.0);
    let nf = F::floor(y + 0.5);
    let n = int_of(nf);
    let f = y - nf;
    let l = std::f32::consts::LN_2;
    let p = 1.0
        + f * (l + f
            * (l * l / 2.0 + f * (l * l * l / 6.0 + f * (l * l * l * l / 24.0 + f * (l * l * l * l * l / 120.0)))));
    p * f32::from_bits(((n + 127).max(1) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_neg_matches_libm() {
        for i in 0..=1200 {
            let e = i as f32 * 0.01;
            let (a, b) = (exp_neg::<PortableFloor>(e), (-e).exp());
            assert_eq!(a.to_bits(), exp_neg::<NativeFloor>(e).to_bits());
            assert!((a - b).abs() <= 4e-6 * b + 1e-9, "{e}: {a} vs {b}");
        }
    }

    #[test]
    fn edge_coverage_is_the_area_and_monotonic() {
        for angle in [0.0f64, 0.2, 0.5, 0.78, 1.2, 1.57] {
            let (a, b) = (angle.cos(), angle.sin());
            let (p, q) = (a.abs().max(b.abs()), a.abs().min(b.abs()));
            let e = Edge {
                a,
                b,
                c: 0.0,
                h: 0.5 * (p + q),
                p,
                q,
            };
            let mut last = -1.0;
            for k in -100..=100 {
                let d = k as f64 * 0.01;
                let c = e.coverage(d);
                // Against a 64 x 64 point count of the unit square.
                let n = 64;
                let mut inside = 0;
                for iy in 0..n {
                    for ix in 0..n {
                        let x = (ix as f64 + 0.5) / n as f64 - 0.5;
                        let y = (iy as f64 + 0.5) / n as f64 - 0.5;
                        if a * x + b * y + d >= 0.0 {
                            inside += 1;
                        }
                    }
                }
                let want = inside as f64 / (n * n) as f64;
                assert!((c - want).abs() < 0.02, "angle {angle} d {d}: {c} vs {want}");
                assert!(c >= last - 1e-12, "not monotonic at angle {angle} d {d}");
                last = c;
            }
        }
    }

    #[test]
    fn fast_quantize_is_quantize() {
        for i in -2000..=600_000 {
            let v = i as f32 * 0.000_5 - 0.3;
            assert_eq!(quantize_fast::<PortableFloor>(v), super::super::quantize(v), "{v}");
            assert_eq!(quantize_fast::<NativeFloor>(v), super::super::quantize(v), "{v}");
        }
        for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e9, -1e9, 254.5, 255.5] {
            assert_eq!(quantize_fast::<PortableFloor>(v), super::super::quantize(v), "{v}");
            assert_eq!(quantize_fast::<NativeFloor>(v), super::super::quantize(v), "{v}");
        }
    }

    #[test]
    fn corner_coverage_is_the_area() {
        // Two edges through one pixel at various angles and offsets,
        // against a 128 x 128 point count.
        let edge = |angle: f64, d: f64| {
            let (a, b) = (angle.cos(), angle.sin());
            let (p, q) = (a.abs().max(b.abs()), a.abs().min(b.abs()));
            Edge {
                a,
                b,
                c: d,
                h: 0.5 * (p + q),
                p,
                q,
            }
        };
        for (a1, d1, a2, d2) in [
            (0.0, 0.1, std::f64::consts::FRAC_PI_2, -0.2),
            (0.3, 0.0, 2.0, 0.1),
            (0.1, 0.2, 3.0, 0.25),
            (1.0, -0.1, 1.3, 0.3),
            (0.0, 0.3, std::f64::consts::PI, 0.3),
        ] {
            let edges = [edge(a1, d1), edge(a2, d2)];
            let n = 128;
            let mut inside = 0;
            for iy in 0..n {
                for ix in 0..n {
                    let x = (ix as f64 + 0.5) / n as f64 - 0.5;
                    let y = (iy as f64 + 0.5) / n as f64 - 0.5;
                    if edges.iter().all(|e| e.a * x + e.b * y + e.c >= 0.0) {
                        inside += 1;
                    }
                }
            }
            let want = inside as f64 / (n * n) as f64;
            let got = coverage(&edges, 0.0, 0.0);
            assert!((got - want).abs() < 0.01, "{a1} {d1} {a2} {d2}: {got} vs {want}");
        }
    }

    #[test]
    fn every_instruction_set_path_draws_the_same_image() {
        use crate::ibvs::camera::CameraMount;
        use crate::plant::world::WorldKind;
        use nalgebra::{Translation3, UnitQuaternion};
        let cfg = RenderConfig::default();
        let (w, h) = (cfg.camera.width as usize, cfg.camera.height as usize);
        for kind in WorldKind::ALL {
            let world = World::new(kind);
            for (x, y, z, yaw) in [
                (-1.0, -2.5, 1.5, std::f64::consts::FRAC_PI_2),
                (0.0, -0.8, 1.0, std::f64::consts::FRAC_PI_2),
                (0.6, -2.2, 0.5, 1.27),
            ] {
                let w_t_c = Isometry3::from_parts(
                    Translation3::new(x, y, z),
                    UnitQuaternion::from_euler_angles(0.05, -0.1, yaw),
                ) * CameraMount::default().body_from_camera();
                let Some(scene) = Scene::new(&world, &cfg, &w_t_c, 4.0) else {
                    panic!("{kind}: not rasterized");
                };
                let mut a = vec![0u8; w * h * 3];
                let mut b = vec![0u8; w * h * 3];
                scene.shade_rows(0, &mut a);
                scene.shade_rows_with::<PortableFloor>(0, &mut b);
                assert!(a == b, "{kind}: the paths differ");
            }
        }
    }

    #[test]
    fn pieces_subtract() {
        let mut p = Pieces::new(0, 100);
        p.subtract(10, 20);
        p.subtract(50, 60);
        p.subtract(-5, 2);
        p.subtract(95, 200);
        p.subtract(30, 29);
        let mut v = p.as_slice().to_vec();
        v.sort();
        assert_eq!(v, vec![(3, 9), (21, 49), (61, 94)]);
        p.subtract(0, 100);
        assert!(p.as_slice().is_empty());
    }
}
