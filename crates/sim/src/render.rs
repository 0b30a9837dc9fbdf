//! A small ray-cast renderer: oriented boxes over a table plane, one
//! directional light with hard shadows, Lambert shading. Deterministic, no GPU.
//! One primary ray per pixel (through its centre) and one shadow ray per hit.

use expo_core::Image;
use rapier3d::glamx::{Quat, Vec3};

/// An oriented box.
#[derive(Clone, Copy, Debug)]
pub struct BoxPrim {
    pub center: Vec3,
    pub rotation: Quat,
    pub half: Vec3,
    pub color: Vec3,
}

/// The table top is the plane z = 0; a dark plate with a faint grid marks the
/// workspace, as on the paper's robot.
#[derive(Clone, Copy, Debug)]
pub struct Table {
    pub half: f32,
    pub plate_half: f32,
    pub grid: f32,
    pub table_color: Vec3,
    pub plate_color: Vec3,
    pub grid_color: Vec3,
}

impl Default for Table {
    fn default() -> Self {
        Self {
            half: 0.5,
            plate_half: 0.2,
            grid: 0.1,
            table_color: Vec3::new(0.72, 0.62, 0.48),
            plate_color: Vec3::new(0.10, 0.10, 0.11),
            grid_color: Vec3::new(0.22, 0.22, 0.24),
        }
    }
}

/// A sphere.
#[derive(Clone, Copy, Debug)]
pub struct SpherePrim {
    pub center: Vec3,
    pub radius: f32,
    pub color: Vec3,
}

#[derive(Clone, Debug)]
pub struct Scene {
    pub table: Table,
    pub boxes: Vec<BoxPrim>,
    pub spheres: Vec<SpherePrim>,
    /// Unit vector pointing towards the light.
    pub light: Vec3,
    pub ambient: f32,
}

/// A pinhole camera.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub eye: Vec3,
    pub forward: Vec3,
    pub up: Vec3,
    pub fov_y_deg: f32,
}

impl Camera {
    pub fn look_at(eye: Vec3, target: Vec3, up: Vec3, fov_y_deg: f32) -> Self {
        Self {
            eye,
            forward: (target - eye).normalize(),
            up,
            fov_y_deg,
        }
    }
}

struct Hit {
    t: f32,
    normal: Vec3,
    color: Vec3,
}

const BACKGROUND_TOP: Vec3 = Vec3::new(0.55, 0.62, 0.72);
const BACKGROUND_BOTTOM: Vec3 = Vec3::new(0.30, 0.30, 0.32);

/// Renders `scene` from `camera` into a `height x width` RGB image.
pub fn render(scene: &Scene, camera: &Camera, height: u32, width: u32) -> Image {
    let forward = camera.forward.normalize();
    let right = forward.cross(camera.up).normalize();
    let up = right.cross(forward);
    let tan = (camera.fov_y_deg.to_radians() * 0.5).tan();
    let aspect = width as f32 / height as f32;
    let mut data = Vec::with_capacity(height as usize * width as usize * 3);
    for y in 0..height {
        let v = (1.0 - (y as f32 + 0.5) / height as f32 * 2.0) * tan;
        for x in 0..width {
            let u = ((x as f32 + 0.5) / width as f32 * 2.0 - 1.0) * tan * aspect;
            let dir = (forward + right * u + up * v).normalize();
            let c = shade(scene, camera.eye, dir);
            for ch in [c.x, c.y, c.z] {
                data.push((ch.clamp(0.0, 1.0) * 255.0 + 0.5) as u8);
            }
        }
    }
    Image {
        height,
        width,
        data,
    }
}

fn shade(scene: &Scene, origin: Vec3, dir: Vec3) -> Vec3 {
    let Some(hit) = trace(scene, origin, dir) else {
        let s = (dir.z * 0.5 + 0.5).clamp(0.0, 1.0);
        return BACKGROUND_BOTTOM.lerp(BACKGROUND_TOP, s);
    };
    let p = origin + dir * hit.t;
    let lambert = hit.normal.dot(scene.light).max(0.0);
    let lit = if lambert > 0.0 && occluded(scene, p + hit.normal * 1e-4, scene.light) {
        0.0
    } else {
        lambert
    };
    hit.color * (scene.ambient + (1.0 - scene.ambient) * lit)
}

fn trace(scene: &Scene, origin: Vec3, dir: Vec3) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    for b in &scene.boxes {
        if let Some((t, normal)) = ray_box(origin, dir, b) {
            if best.as_ref().is_none_or(|h| t < h.t) {
                best = Some(Hit {
                    t,
                    normal,
                    color: b.color,
                });
            }
        }
    }
    for sp in &scene.spheres {
        if let Some(t) = ray_sphere(origin, dir, sp) {
            if best.as_ref().is_none_or(|h| t < h.t) {
                best = Some(Hit {
                    t,
                    normal: (origin + dir * t - sp.center).normalize(),
                    color: sp.color,
                });
            }
        }
    }
    if let Some((t, color)) = ray_table(&scene.table, origin, dir) {
        if best.as_ref().is_none_or(|h| t < h.t) {
            best = Some(Hit {
                t,
                normal: Vec3::Z,
                color,
            });
        }
    }
    best
}

fn occluded(scene: &Scene, origin: Vec3, dir: Vec3) -> bool {
    scene
        .boxes
        .iter()
        .any(|b| ray_box(origin, dir, b).is_some())
        || scene
            .spheres
            .iter()
            .any(|sp| ray_sphere(origin, dir, sp).is_some())
}

/// Nearest positive hit of a ray (unit `dir`) with a sphere; a ray starting
/// inside it does not hit it.
fn ray_sphere(origin: Vec3, dir: Vec3, sp: &SpherePrim) -> Option<f32> {
    let o = origin - sp.center;
    let b = o.dot(dir);
    let c = o.length_squared() - sp.radius * sp.radius;
    if c <= 0.0 {
        return None;
    }
    let disc = b * b - c;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    (t > 0.0).then_some(t)
}

/// Nearest positive hit of a ray with an oriented box: `(t, world normal)`.
/// A ray starting inside the box does not hit it.
fn ray_box(origin: Vec3, dir: Vec3, b: &BoxPrim) -> Option<(f32, Vec3)> {
    let inv = b.rotation.inverse();
    let o = inv * (origin - b.center);
    let d = inv * dir;
    let (oa, da, ha) = (o.to_array(), d.to_array(), b.half.to_array());
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = f32::INFINITY;
    let mut axis = 0;
    for i in 0..3 {
        if da[i].abs() < 1e-9 {
            if oa[i].abs() > ha[i] {
                return None;
            }
            continue;
        }
        let t1 = (-ha[i] - oa[i]) / da[i];
        let t2 = (ha[i] - oa[i]) / da[i];
        let (lo, hi) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
        if lo > t_near {
            t_near = lo;
            axis = i;
        }
        t_far = t_far.min(hi);
        if t_near > t_far {
            return None;
        }
    }
    if t_near <= 0.0 {
        return None;
    }
    let mut n = [0.0f32; 3];
    n[axis] = -da[axis].signum();
    Some((t_near, b.rotation * Vec3::from_array(n)))
}

fn ray_table(table: &Table, origin: Vec3, dir: Vec3) -> Option<(f32, Vec3)> {
    if dir.z >= -1e-9 || origin.z <= 0.0 {
        return None;
    }
    let t = -origin.z / dir.z;
    let p = origin + dir * t;
    if p.x.abs() > table.half || p.y.abs() > table.half {
        return None;
    }
    let on_plate = p.x.abs() <= table.plate_half && p.y.abs() <= table.plate_half;
    if !on_plate {
        return Some((t, table.table_color));
    }
    let line = |c: f32| {
        let m = (c / table.grid).rem_euclid(1.0);
        !(0.05..=0.95).contains(&m)
    };
    let color = if line(p.x) || line(p.y) {
        table.grid_color
    } else {
        table.plate_color
    };
    Some((t, color))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_hits_box_face_with_outward_normal() {
        let b = BoxPrim {
            center: Vec3::new(0.0, 0.0, 1.0),
            rotation: Quat::IDENTITY,
            half: Vec3::splat(0.5),
            color: Vec3::ONE,
        };
        let (t, n) = ray_box(Vec3::new(0.0, 0.0, 3.0), -Vec3::Z, &b).unwrap();
        assert!((t - 1.5).abs() < 1e-6);
        assert!((n - Vec3::Z).length() < 1e-6);
        assert!(ray_box(Vec3::new(2.0, 0.0, 3.0), -Vec3::Z, &b).is_none());
        // Rotated 45 degrees about z: the corner now reaches x = 0.707.
        let r = BoxPrim {
            rotation: Quat::from_rotation_z(std::f32::consts::FRAC_PI_4),
            ..b
        };
        assert!(ray_box(Vec3::new(0.65, 0.0, 3.0), -Vec3::Z, &r).is_some());
        assert!(ray_box(Vec3::new(0.65, 0.0, 3.0), -Vec3::Z, &b).is_none());
    }

    #[test]
    fn rays_hit_a_sphere_at_its_surface_or_miss_it() {
        let sp = SpherePrim {
            center: Vec3::new(0.0, 0.0, 1.0),
            radius: 0.5,
            color: Vec3::ONE,
        };
        let t = ray_sphere(Vec3::new(0.0, 0.0, 3.0), -Vec3::Z, &sp).unwrap();
        assert!((t - 1.5).abs() < 1e-5, "{t}");
        assert!(ray_sphere(Vec3::new(0.6, 0.0, 3.0), -Vec3::Z, &sp).is_none());
        assert!(ray_sphere(Vec3::new(0.0, 0.0, 3.0), Vec3::Z, &sp).is_none());
        assert!(ray_sphere(Vec3::new(0.0, 0.0, 1.0), Vec3::Z, &sp).is_none());
    }

    #[test]
    fn shadowed_table_is_darker_than_lit_table() {
        let scene = Scene {
            table: Table::default(),
            boxes: vec![BoxPrim {
                center: Vec3::new(0.0, 0.0, 0.2),
                rotation: Quat::IDENTITY,
                half: Vec3::new(0.05, 0.05, 0.01),
                color: Vec3::ONE,
            }],
            spheres: vec![],
            light: Vec3::Z,
            ambient: 0.3,
        };
        let under = shade(
            &scene,
            Vec3::new(0.1, 0.0, 0.1),
            Vec3::new(-1.0, 0.0, -1.0).normalize(),
        );
        let beside = shade(
            &scene,
            Vec3::new(0.27, 0.0, 0.1),
            Vec3::new(-1.0, 0.0, -1.0).normalize(),
        );
        // Both points are on the plate (same albedo); only one is in shadow.
        assert!(under.x < beside.x * 0.5, "{under} vs {beside}");
    }
}
