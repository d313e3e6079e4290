//! Software renderer of the robot's camera: per-column ray casting against
//! the wall grid (a 2.5D engine: walls, obstacles, floor and ceiling cast per
//! pixel), then people as upright cylinder-shaded sprites, far to near, each
//! column clipped by the wall depth. Frames leave as JPEG (quality 80), the
//! same bytes a robot client would send.

use image::RgbImage;

use super::people::{Appearance, Gender, Pattern};
use super::world::{FloorMaterial, WallMaterial, WallPattern, World, WALL_HEIGHT};
use super::SimError;
use crate::control::Pose2;

/// A pinhole camera on the robot. The defaults are the GO2 head camera:
/// 640×480, 90° horizontal field of view, 0.5 m above the floor, pitched
/// slightly up (as a y-shear: the horizon sits `horizon_shift` px below the
/// image centre) so that a person 2 m away is seen head to knee.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, radians.
    pub hfov: f32,
    /// Height above the floor, metres.
    pub height_m: f32,
    /// Rows the horizon lies below the image centre.
    pub horizon_shift: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            hfov: 90f32.to_radians(),
            height_m: 0.5,
            horizon_shift: 60.0,
        }
    }
}

impl Camera {
    /// Focal length in pixels.
    pub fn focal(&self) -> f32 {
        self.width as f32 * 0.5 / (self.hfov * 0.5).tan()
    }
    /// Principal point column.
    pub fn cx(&self) -> f32 {
        self.width as f32 * 0.5
    }
    /// Row of the horizon.
    pub fn horizon(&self) -> f32 {
        self.height as f32 * 0.5 + self.horizon_shift
    }
    /// Image column of a body-frame point (x forward, y left); `None` behind.
    pub fn column_of(&self, local: [f32; 2]) -> Option<f32> {
        (local[0] > 1e-3).then(|| self.cx() - self.focal() * local[1] / local[0])
    }
}

/// One person as the renderer needs them.
#[derive(Debug, Clone, Copy)]
pub struct Figure<'a> {
    pub pos: [f32; 2],
    pub yaw: f32,
    pub phase: f32,
    pub appearance: &'a Appearance,
}

/// Reusable buffers for rendering one camera.
#[derive(Debug, Clone)]
pub struct Renderer {
    pub camera: Camera,
    zbuf: Vec<f32>,
    /// Per pixel of the last frame: 0 = no person, `i + 1` = `people[i]`.
    ids: Vec<u8>,
}

/// Light falloff with distance: ambient plus a decaying term.
fn atten(d: f32) -> f32 {
    0.4 + 0.6 * (-d / 10.0).exp()
}

fn hash2(a: i32, b: i32) -> f32 {
    let mut h = (a as u32).wrapping_mul(0x9E37_79B1) ^ (b as u32).wrapping_mul(0x85EB_CA77);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    (h & 0xFFFF) as f32 / 65535.0
}

fn wall_texture(m: &WallMaterial, u: f32, v: f32) -> f32 {
    let base = if v < 0.1 { 0.6 } else { 1.0 };
    base * match m.pattern {
        WallPattern::Plain => 1.0 - 0.05 * (v / WALL_HEIGHT),
        WallPattern::Bricks => {
            let row = (v / 0.25).floor();
            let off = if row as i32 % 2 == 0 { 0.0 } else { 0.25 };
            let uu = (u + off) / 0.5;
            let (fu, fv) = (uu.fract(), (v / 0.25).fract());
            if fu < 0.05 || fv < 0.1 {
                1.15
            } else {
                0.9 + 0.15 * hash2(uu.floor() as i32, row as i32)
            }
        }
        WallPattern::Panels => {
            let fu = (u / 1.0).fract();
            if fu < 0.03 || (v - 1.0).abs() < 0.04 {
                0.7
            } else {
                1.0
            }
        }
        WallPattern::Stripes => {
            if ((u / 0.2).floor() as i32) % 2 == 0 {
                1.0
            } else {
                0.86
            }
        }
    }
}

fn floor_color(f: &FloorMaterial, x: f32, y: f32) -> [f32; 3] {
    let (tx, ty) = (x / f.tile, y / f.tile);
    let (fx, fy) = (tx.fract(), ty.fract());
    if fx < 0.03 || fy < 0.03 {
        return [f.a[0] * 0.7, f.a[1] * 0.7, f.a[2] * 0.7];
    }
    if (tx.floor() as i32 + ty.floor() as i32) & 1 == 0 {
        f.a
    } else {
        f.b
    }
}

#[inline]
fn put(buf: &mut [u8], i: usize, c: [f32; 3], k: f32) {
    buf[i] = (c[0] * k * 255.0).clamp(0.0, 255.0) as u8;
    buf[i + 1] = (c[1] * k * 255.0).clamp(0.0, 255.0) as u8;
    buf[i + 2] = (c[2] * k * 255.0).clamp(0.0, 255.0) as u8;
}

/// The colour of a person's figure at body coordinates: `u` ∈ [−1, 1]
/// across (1 = 0.26 m), `z` metres above the floor; `None` where the figure
/// is transparent. `front`: the face is towards the camera.
fn figure_color(a: &Appearance, u: f32, z: f32, phase: f32, front: bool) -> Option<[f32; 3]> {
    let h = a.height;
    let au = u.abs();
    let skin = a.skin_rgb();
    let hair = a.hair_rgb();
    let woman = a.gender == Gender::Woman;
    // Head.
    let hz = h - 0.115;
    let (du, dz) = (u / 0.33, (z - hz) / 0.115);
    if du * du + dz * dz <= 1.0 {
        let is_hair = !front || z > hz + if woman { 0.045 } else { 0.065 } || (woman && au > 0.24);
        return Some(if is_hair { hair } else { skin });
    }
    if z > h {
        return None;
    }
    let shoulder = h - 0.27;
    // Long hair (women): down the back, or beside the neck from the front.
    if woman && z < hz && z > h - 0.45 && au < 0.42 && (!front || (au > 0.16 && z > h - 0.4)) {
        return Some(hair);
    }
    if z > shoulder {
        return (au < 0.15 && z < h - 0.2).then_some(skin);
    }
    let waist = 0.52 * h;
    let shirt = || {
        let c = a.shirt.rgb();
        let dark = match a.pattern {
            Pattern::Plain => false,
            Pattern::Striped => ((z / 0.07).floor() as i32) % 2 == 0,
            Pattern::Checked => {
                (((u * 0.26 / 0.07).floor() as i32) + ((z / 0.07).floor() as i32)) & 1 == 0
            }
        };
        if dark {
            [c[0] * 0.62, c[1] * 0.62, c[2] * 0.62]
        } else {
            c
        }
    };
    // Torso with rounded shoulders.
    let torso_half = if z > shoulder - 0.05 {
        0.62 - (z - (shoulder - 0.05)) * 4.0
    } else {
        0.62
    };
    if z >= waist && au < torso_half {
        return Some(shirt());
    }
    // Arms: sleeves, then forearms and hands.
    if (0.64..0.95).contains(&au) && z > 0.44 * h && z < shoulder - 0.02 {
        return Some(if z > 0.66 * h { shirt() } else { skin });
    }
    let pants = a.pants.rgb();
    if z >= 0.47 * h && z < waist && au < 0.6 {
        return Some(pants);
    }
    if z < 0.47 * h {
        let swing = 0.07 * phase.sin();
        let (l, r) = ((u + 0.3 + swing).abs(), (u - 0.3 - swing).abs());
        if l < 0.24 || r < 0.24 {
            return Some(if z < 0.06 { [0.12, 0.1, 0.09] } else { pants });
        }
    }
    None
}

impl Renderer {
    pub fn new(camera: Camera) -> Self {
        Self {
            camera,
            zbuf: vec![f32::INFINITY; camera.width as usize],
            ids: Vec::new(),
        }
    }

    /// Which person each pixel of the last rendered frame shows (row-major,
    /// 0 = none, `i + 1` = the `i`-th figure passed to [`Renderer::render`]):
    /// the ground truth that vision pre-training learns from.
    pub fn person_ids(&self) -> &[u8] {
        &self.ids
    }

    /// Renders the view from `pose` (the camera sits at the robot's
    /// position, looking along its yaw).
    pub fn render(&mut self, world: &World, pose: Pose2, people: &[Figure]) -> RgbImage {
        let cam = self.camera;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let f = cam.focal();
        let cx = cam.cx();
        let hor = cam.horizon();
        let ch = cam.height_m;
        let mut buf = vec![0u8; w * h * 3];
        let (s, c) = pose.yaw.sin_cos();
        let o = [pose.x, pose.y];
        let tint = world.tint;
        let wall_mats = &world.wall_materials;
        self.zbuf.resize(w, f32::INFINITY);
        self.ids.clear();
        self.ids.resize(w * h, 0);
        for col in 0..w {
            let sx = (col as f32 + 0.5 - cx) / f;
            // Body direction (1, −sx) in the world frame; unit forward component.
            let dir = [c + s * sx, s - c * sx];
            let hit = world.ray_cast(o, dir, 200.0);
            let depth = hit.map(|h| h.t).unwrap_or(200.0);
            self.zbuf[col] = depth;
            let top = hor - f * (WALL_HEIGHT - ch) / depth;
            let bottom = hor + f * ch / depth;
            let (wall_mat, wall_k, u_tex) = match hit {
                Some(hh) => {
                    let id = world.cells[hh.cell.1 * world.w + hh.cell.0] as usize;
                    let m = wall_mats
                        .get(id.saturating_sub(1))
                        .copied()
                        .unwrap_or(wall_mats[0]);
                    let before = [
                        o[0] + dir[0] * (depth - 0.05),
                        o[1] + dir[1] * (depth - 0.05),
                    ];
                    let side = if hh.x_side { 1.0 } else { 0.8 };
                    (m, world.light_at(before) * side * atten(depth), hh.u)
                }
                None => (wall_mats[0], 0.0, 0.0),
            };
            for row in 0..h {
                let r = row as f32 + 0.5;
                let i = (row * w + col) * 3;
                let (color, k) = if r < top {
                    let z = f * (WALL_HEIGHT - ch) / (hor - r);
                    let p = [o[0] + dir[0] * z, o[1] + dir[1] * z];
                    let panel = {
                        let (fx, fy) = ((p[0] / 2.0).fract(), (p[1] / 2.0).fract());
                        if (0.3..0.7).contains(&fx) && (0.3..0.7).contains(&fy) {
                            1.15
                        } else {
                            1.0
                        }
                    };
                    (world.ceiling, world.light_at(p) * atten(z) * panel)
                } else if r < bottom {
                    let v = ch + (hor - r) * depth / f;
                    (wall_mat.base, wall_k * wall_texture(&wall_mat, u_tex, v))
                } else {
                    let z = f * ch / (r - hor);
                    let p = [o[0] + dir[0] * z, o[1] + dir[1] * z];
                    let room = world.room_at(p);
                    let fm = world.floors.get(room).copied().unwrap_or(FloorMaterial {
                        a: [0.4; 3],
                        b: [0.35; 3],
                        tile: 1.0,
                    });
                    (floor_color(&fm, p[0], p[1]), world.light_at(p) * atten(z))
                };
                put(
                    &mut buf,
                    i,
                    [color[0] * tint[0], color[1] * tint[1], color[2] * tint[2]],
                    k,
                );
            }
        }
        // People, far to near.
        let mut order: Vec<(f32, usize)> = people
            .iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let l = pose.to_local(p.pos);
                (l[0] > 0.15).then_some((l[0], i))
            })
            .collect();
        order.sort_by(|a, b| b.0.total_cmp(&a.0));
        const HALF_W: f32 = 0.26;
        for (depth, i) in order {
            let p = &people[i];
            let l = pose.to_local(p.pos);
            let center = cx - f * l[1] / depth;
            let half_px = f * HALF_W / depth;
            let feet = hor + f * ch / depth;
            let head = hor - f * (p.appearance.height - ch) / depth;
            let c0 = (center - half_px).floor().max(0.0) as usize;
            let c1 = ((center + half_px).ceil().max(0.0) as usize).min(w);
            let r0 = head.floor().max(0.0) as usize;
            let r1 = (feet.ceil().max(0.0) as usize).min(h);
            let to_cam = [o[0] - p.pos[0], o[1] - p.pos[1]];
            let front = p.yaw.cos() * to_cam[0] + p.yaw.sin() * to_cam[1] > 0.0;
            let k_light = world.light_at(p.pos) * atten(depth);
            let m_per_px = depth / f;
            for col in c0..c1 {
                if depth >= self.zbuf[col] {
                    continue;
                }
                let u = (col as f32 + 0.5 - center) / half_px;
                if u.abs() > 1.0 {
                    continue;
                }
                // Cylinder shading; mirrored when seen from behind.
                let shade = k_light * (0.75 + 0.25 * (1.0 - u * u).sqrt());
                let uu = if front { u } else { -u };
                for row in r0..r1 {
                    let z = ch + (hor - (row as f32 + 0.5)) * m_per_px;
                    if let Some(col_rgb) = figure_color(p.appearance, uu, z, p.phase, front) {
                        self.ids[row * w + col] = (i + 1).min(255) as u8;
                        put(
                            &mut buf,
                            (row * w + col) * 3,
                            [
                                col_rgb[0] * tint[0],
                                col_rgb[1] * tint[1],
                                col_rgb[2] * tint[2],
                            ],
                            shade,
                        );
                    }
                }
            }
        }
        // The buffer has exactly w·h·3 bytes, so this cannot fail.
        RgbImage::from_raw(cam.width, cam.height, buf).unwrap_or_default()
    }
}

/// JPEG-encodes a frame at `quality` (the robot client uses 80).
pub fn encode_jpeg(img: &RgbImage, quality: u8) -> Result<Vec<u8>, SimError> {
    let mut out = Vec::with_capacity(64 * 1024);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode_image(img)
        .map_err(|e| SimError::Image(e.to_string()))?;
    Ok(out)
}
