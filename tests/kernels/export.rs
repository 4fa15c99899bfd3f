//! The scene export (density volume, marching-cubes mesh, vertex colours) on models whose
//! surface is known: a ball of density, static or carried along x by the deformation.
use glam::Vec3;
use ndvg_core::data::Aabb;
use ndvg_core::export::{scene_at_time, ExportSettings};
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{CompositeSettings, SampleSettings};
use ndvg_core::model::{HostColor, HostDeformation, Model};
use ndvg_core::reference::encoding::encode_rows;
use ndvg_core::reference::grid::{grid_sample, GridShape};
use ndvg_core::reference::mlp::mlp_forward;
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::render::{RenderGeometry, TrainedModel};
use ndvg_core::shared::{grid_vertex, sigmoid, softplus, InputEncoding};
use ndvg_tests::*;

const BOUNDS: Aabb = Aabb {
    min: Vec3::splat(-1.0),
    max: Vec3::splat(1.0),
};
const RES: [u32; 3] = [25, 25, 25];
/// Raw density 40 (0.5 - |x|): a ball whose alpha falls off over a tenth of the box.
const SLOPE: f64 = 40.0;
const INTERVAL: f64 = 0.5;
const RAW_COLOR: [f32; 3] = [1.0, -1.0, 0.0];

fn geometry() -> RenderGeometry {
    RenderGeometry {
        sampling: SampleSettings {
            bounds: BOUNDS,
            near: 0.5,
            far: 6.0,
            step_dist: 0.05,
            steps_per_ray: 64,
            jitter_seed: None,
        },
        composite: CompositeSettings {
            shift: alpha_shift(1e-2),
            interval: INTERVAL,
            bg: 1.0,
            far: 6.0,
            t_stop: 0.0,
        },
        color_thres: 0.0,
    }
}

/// A deformation MLP with dx = (speed t, 0, 0) and no occlusion (as in the viewer's tests:
/// row 0 of each layer passes the raw t column, encoded column 77, through one ReLU unit).
fn deformation(speed: f32) -> Vec<f32> {
    let shape = MlpShape::DEFORMATION;
    let mut p = vec![0.0f32; shape.n_params()];
    for (l, (w, b)) in shape.offsets().into_iter().enumerate() {
        let last = l + 1 == shape.n_layers;
        p[w + if l == 0 { 77 } else { 0 }] = if last { speed } else { 1.0 };
        if last {
            p[b + 3] = 30.0;
        }
    }
    p
}

fn ball(fine: bool, speed: f32) -> (TrainedModel, Vec<f32>, Vec<f32>) {
    let ctx = ctx();
    let n = RES.iter().product::<u32>() as usize;
    let density: Vec<f32> = (0..n)
        .map(|i| (SLOPE * (0.5 - grid_vertex(&BOUNDS, RES, i).length() as f64)) as f32)
        .collect();
    let dres = [3u32, 3, 3];
    let dgrid = vec![0.0f32; 4 * 27];
    let mut r = rng(11);
    let (features, color_mlp) = (
        noise(&mut r, 12 * n, -1.0, 1.0),
        crate::model::he_init(&MlpShape::COLOR, &mut r),
    );
    let model = if fine {
        Model::build(
            ctx,
            BOUNDS,
            Some(HostDeformation::new(dres, &dgrid, &deformation(speed))),
            RES,
            &density,
            HostColor::FeatureMlp {
                features: &features,
                mlp: &color_mlp,
            },
        )
        .unwrap()
    } else {
        let color: Vec<f32> = RAW_COLOR.iter().flat_map(|&c| vec![c; n]).collect();
        Model::build(
            ctx,
            BOUNDS,
            Some(HostDeformation::new(dres, &dgrid, &deformation(speed))),
            RES,
            &density,
            HostColor::Grid(&color),
        )
        .unwrap()
    };
    let trained = TrainedModel {
        model: model.without_gradients(),
        deform_mask: None,
        time_masks: None,
        geometry: geometry(),
        stage: "test".into(),
        step: 0,
        camera_gains: None,
    };
    (trained, features, color_mlp)
}

/// The radius where alpha over one interval is `level` (the raw density is linear in |x|).
fn expected_radius(level: f64) -> f64 {
    let sigma = -(1.0 - level).ln() / INTERVAL;
    let raw = (sigma.exp() - 1.0).ln() - alpha_shift(1e-2);
    0.5 - raw / SLOPE
}

fn centroid(positions: &[Vec3]) -> Vec3 {
    positions.iter().copied().sum::<Vec3>() / positions.len().max(1) as f32
}

#[test]
fn a_ball_of_density_exports_as_a_closed_ball_with_its_colour() {
    let (model, ..) = ball(false, 0.0);
    let level = 0.5;
    let s = scene_at_time(
        ctx(),
        &model,
        &ExportSettings {
            time: 0.3,
            resolution: 41,
            level,
        },
    )
    .unwrap();
    assert_eq!(s.res, [41, 41, 41]);
    // The volume is the activated density at each vertex.
    let index = |x: usize, y: usize, z: usize| (x * 41 + y) * 41 + z;
    for i in [
        index(20, 20, 20),
        index(20, 20, 26),
        index(20, 13, 20),
        index(0, 0, 0),
    ] {
        let p = grid_vertex(&BOUNDS, [41; 3], i);
        // On an axis |x| is linear between the model grid's vertices, so trilinear is exact.
        let want = softplus(SLOPE * (0.5 - p.length() as f64) + alpha_shift(1e-2));
        assert!(
            (s.density[i] as f64 - want).abs() < 0.05 * want.max(1.0),
            "density at {p}: {} against {want}",
            s.density[i]
        );
    }
    let r = expected_radius(level as f64);
    let want = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
    let volume = s.mesh.volume();
    println!(
        "ball: {} vertices, volume {volume:.4} against {want:.4} (radius {r:.3})",
        s.mesh.positions.len()
    );
    assert!(
        (volume / want - 1.0).abs() < 0.05,
        "enclosed volume {volume} against {want}"
    );
    assert!(centroid(&s.mesh.positions).length() < 0.01);
    let rgb = RAW_COLOR.map(|c| sigmoid(c as f64) as f32);
    for c in &s.colors {
        assert!(
            c.iter().zip(rgb).all(|(a, b)| (a - b).abs() < 1e-5),
            "vertex colour {c:?} against {rgb:?}"
        );
    }
}

#[test]
fn the_mesh_follows_the_deformation_through_time() {
    // x' = x + 0.6 t: the ball sits at x = -0.6 t in the world.
    let (model, ..) = ball(false, 0.6);
    let at = |t: f32| {
        scene_at_time(
            ctx(),
            &model,
            &ExportSettings {
                time: t,
                resolution: 33,
                level: 0.5,
            },
        )
        .unwrap()
    };
    let (c0, c1) = (
        centroid(&at(0.0).mesh.positions),
        centroid(&at(0.5).mesh.positions),
    );
    println!("moving ball: centroid {c0} at t = 0, {c1} at t = 0.5");
    assert!(
        (c1.x - c0.x + 0.3).abs() < 0.02 && (c1.y - c0.y).abs() < 0.01,
        "centroid moved from {c0} to {c1}"
    );
}

#[test]
fn fine_vertex_colours_match_the_reference_colour_mlp() {
    let (model, features, color_mlp) = ball(true, 0.0);
    let s = scene_at_time(
        ctx(),
        &model,
        &ExportSettings {
            time: 0.0,
            resolution: 25,
            level: 0.5,
        },
    )
    .unwrap();
    assert!(s.mesh.positions.len() > 100);
    let grid = GridShape {
        channels: 12,
        res: RES.map(|r| r as usize),
        xyz_min: [-1.0; 3],
        xyz_max: [1.0; 3],
    };
    let (features, params) = (f64s(&features), f64s(&color_mlp));
    let mut worst = 0.0f64;
    for (k, (p, n)) in s
        .mesh
        .positions
        .iter()
        .zip(&s.mesh.normals)
        .enumerate()
        .step_by(37)
    {
        let x = p.as_dvec3().to_array();
        let mut raw = grid_sample(&grid, &features, &x);
        raw.extend(x);
        raw.extend((-n.as_dvec3()).normalize().to_array());
        let out = mlp_forward(
            &MlpShape::COLOR,
            &params,
            &encode_rows(&InputEncoding::COLOR, &raw),
        );
        for (got, raw) in s.colors[k].iter().zip(&out) {
            worst = nan_max(worst, (*got as f64 - sigmoid(*raw)).abs());
        }
    }
    println!("fine vertex colours: worst difference {worst:.2e}");
    assert!(worst < 2e-3, "worst colour difference {worst}");
}

#[test]
fn export_files_are_well_formed() {
    let (model, ..) = ball(false, 0.0);
    let s = scene_at_time(
        ctx(),
        &model,
        &ExportSettings {
            time: 0.0,
            resolution: 21,
            level: 0.5,
        },
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("ndvg-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (ply, npy) = (dir.join("ball.ply"), dir.join("ball.npy"));
    s.write_ply(&ply).unwrap();
    s.write_volume(&npy).unwrap();
    // PLY: the header's counts, then exactly that many records.
    let bytes = std::fs::read(&ply).unwrap();
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    let count = |what: &str| {
        header
            .lines()
            .find_map(|l| l.strip_prefix(&format!("element {what} ")))
            .unwrap()
            .parse::<usize>()
            .unwrap()
    };
    assert_eq!(
        (count("vertex"), count("face")),
        (s.mesh.positions.len(), s.mesh.triangles.len())
    );
    assert_eq!(bytes.len() - end, count("vertex") * 27 + count("face") * 13);
    // NPY: magic, a header whose shape is the grid's, the data 64-byte aligned.
    let npy_bytes = std::fs::read(&npy).unwrap();
    assert_eq!(&npy_bytes[..8], b"\x93NUMPY\x01\x00");
    let hl = u16::from_le_bytes([npy_bytes[8], npy_bytes[9]]) as usize;
    assert_eq!((10 + hl) % 64, 0);
    assert!(std::str::from_utf8(&npy_bytes[10..10 + hl])
        .unwrap()
        .contains("'shape': (21, 21, 21)"));
    assert_eq!(npy_bytes.len() - 10 - hl, 4 * 21 * 21 * 21);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("ball.npy.json")).unwrap()).unwrap();
    assert_eq!(meta["interval"].as_f64(), Some(INTERVAL));
    // Bad settings are refused with the reason.
    for bad in [
        ExportSettings {
            time: 1.5,
            ..Default::default()
        },
        ExportSettings {
            level: 0.0,
            ..Default::default()
        },
        ExportSettings {
            resolution: 1,
            ..Default::default()
        },
    ] {
        let e = scene_at_time(ctx(), &model, &bad).unwrap_err().to_string();
        assert!(e.contains("export"), "{e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
