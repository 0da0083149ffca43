//! `cargo xtask render`: one RGB-D frame of a scene from a pose.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use glam::Vec3;
use mapping::CameraPose;
use sim::{Camera, Frame, LoadOptions, Raycaster, RenderOptions, UpAxis};

use crate::npy;

/// Arguments of `cargo xtask render`.
#[derive(clap::Args, Debug, Clone)]
pub struct RenderArgs {
    /// Scene file (.glb, .gltf, .obj, .ply, ROS map .yaml, HouseExpo .json).
    #[arg(long)]
    pub scene: PathBuf,
    /// Up axis of a mesh file: y (glTF, Habitat) or z (scans, Gazebo).
    #[arg(long)]
    pub up: Option<UpAxis>,
    /// Camera position X,Y,Z in our world frame (Y up, after the up-axis
    /// conversion), metres.
    #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
    pub pos: Vec3,
    /// Heading, radians: 0 looks along -Z, positive turns left.
    #[arg(long, allow_hyphen_values = true)]
    pub yaw: f32,
    /// Image size WxH, pixels.
    #[arg(long, default_value = "256x256", value_parser = parse_size)]
    pub size: (usize, usize),
    /// Horizontal field of view, degrees.
    #[arg(long, default_value_t = 90.0)]
    pub hfov: f32,
    /// Depth range, metres (farther reads 0).
    #[arg(long, default_value_t = 10.0)]
    pub max_depth: f32,
    /// Output folder for depth.npy (float32, planar metres) and rgb.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Render N more times and print the throughput as one JSON line.
    #[arg(long)]
    pub repeat: Option<usize>,
}

/// Parses `X,Y,Z`.
pub fn parse_vec3(s: &str) -> Result<Vec3, String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f32>()
                .map_err(|_| format!("expected X,Y,Z numbers, got {s:?}"))
        })
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok(Vec3::new(*x, *y, *z)),
        _ => Err(format!("expected X,Y,Z (three finite numbers), got {s:?}")),
    }
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got {s:?}"))?;
    let p = |x: &str| {
        x.trim()
            .parse::<usize>()
            .ok()
            .filter(|&n| (1..=16384).contains(&n))
    };
    match (p(w), p(h)) {
        (Some(w), Some(h)) => Ok((w, h)),
        _ => Err(format!("expected WxH with sides 1..16384, got {s:?}")),
    }
}

/// Runs the command.
pub fn run(a: &RenderArgs) -> Result<()> {
    if a.hfov.is_nan() || a.hfov <= 0.0 || a.hfov >= 180.0 {
        bail!("--hfov {} must be in (0, 180) degrees", a.hfov);
    }
    if a.max_depth.is_nan() || a.max_depth <= 0.0 {
        bail!("--max-depth {} must be positive", a.max_depth);
    }
    let opts = LoadOptions {
        up: a.up,
        ..Default::default()
    };
    let scene = sim::load_scene(&a.scene, &opts)?;
    let caster = Raycaster::new(&scene);
    let camera = Camera {
        width: a.size.0,
        height: a.size.1,
        hfov_rad: a.hfov.to_radians(),
        max_depth_m: a.max_depth,
    };
    let pose = CameraPose::from_yaw(a.pos, a.yaw);
    let mut frame = Frame::new(camera.width, camera.height);
    caster.render(&scene, &camera, &pose, RenderOptions::default(), &mut frame);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let depth: Vec<f64> = frame.depth.iter().map(|&d| f64::from(d)).collect();
    crate::write_atomic(
        &a.out.join("depth.npy"),
        &npy::encode(&[camera.height, camera.width], npy::Dtype::F32, &depth),
    )?;
    let mut png = Vec::new();
    image::RgbImage::from_raw(camera.width as u32, camera.height as u32, frame.rgb.clone())
        .context("RGB buffer size")?
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    crate::write_atomic(&a.out.join("rgb.png"), &png)?;
    let hits = frame.depth.iter().filter(|&&d| d > 0.0).count();
    eprintln!(
        "{}: {} triangles; {}x{} frame, {:.1} % of pixels hit; wrote {}/depth.npy and rgb.png",
        scene.name(),
        scene.triangles().len(),
        camera.width,
        camera.height,
        100.0 * hits as f64 / frame.depth.len() as f64,
        a.out.display()
    );
    if let Some(n) = a.repeat.filter(|&n| n > 0) {
        let rays = (camera.width * camera.height * n) as f64;
        let time = |opts: RenderOptions, frame: &mut Frame| {
            let t = Instant::now();
            for _ in 0..n {
                caster.render(&scene, &camera, &pose, opts, frame);
            }
            t.elapsed().as_secs_f64()
        };
        let rgbd = time(RenderOptions::default(), &mut frame);
        let depth_only = time(
            RenderOptions {
                rgb: false,
                parallel: true,
            },
            &mut frame,
        );
        println!(
            "{}",
            serde_json::json!({
                "scene": scene.name(),
                "triangles": scene.triangles().len(),
                "width": camera.width,
                "height": camera.height,
                "frames": n,
                "threads": rayon::current_num_threads(),
                "mrays_per_s": rays / rgbd / 1e6,
                "ms_per_frame": 1e3 * rgbd / n as f64,
                "depth_only_mrays_per_s": rays / depth_only / 1e6,
            })
        );
    }
    Ok(())
}
