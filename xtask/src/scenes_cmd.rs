//! `cargo xtask scenes`: lists a dataset's scenes with their explorable area
//! and size, and optionally draws each one from above.

use std::path::PathBuf;

use anyhow::{Context, Result};
use rayon::prelude::*;
use sim::dataset::{Dataset, SceneAsset, Split};
use sim::{Footprint, LoadOptions, UpAxis};

use crate::workspace_root;

/// Arguments of `cargo xtask scenes`.
#[derive(clap::Args, Debug, Clone)]
pub struct ScenesArgs {
    /// Built-in dataset (procgen-small, procgen-large, procgen-furnished, procgen-wide, floorplans, meshes), a
    /// manifest .json, or a folder of scene files.
    #[arg(long, default_value = "procgen-small")]
    pub dataset: String,
    /// Split: train, val, test or all.
    #[arg(long, default_value = "all")]
    pub split: Split,
    /// Up axis for mesh files of a folder dataset.
    #[arg(long)]
    pub up: Option<UpAxis>,
    /// Write a top-down PNG per scene into this folder (obstacles dark,
    /// floor grey, explorable area green, no floor black).
    #[arg(long)]
    pub topdown: Option<PathBuf>,
    /// Also write the dataset's manifest (scenes and splits) as JSON here.
    #[arg(long)]
    pub manifest: Option<PathBuf>,
}

struct Row {
    id: String,
    triangles: usize,
    size: [f32; 3],
    floor_y: f32,
    explorable_m2: f64,
}

/// Runs the command.
pub fn run(a: &ScenesArgs) -> Result<()> {
    let opts = LoadOptions {
        up: a.up,
        ..Default::default()
    };
    let ds = Dataset::open(&a.dataset, &workspace_root().join("data"), &opts)?;
    let entries = ds.split(a.split);
    if let Some(dir) = &a.topdown {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let rows: Vec<Result<Row>> = entries
        .par_iter()
        .map(|e| {
            let scene = ds.load(e)?;
            let asset = SceneAsset::new(scene, &Footprint::default(), 0.05)?;
            if let Some(dir) = &a.topdown {
                let g = asset.topdown.geometry;
                let mut img = image::RgbImage::new(g.cols as u32, g.rows as u32);
                for (i, px) in img.pixels_mut().enumerate() {
                    px.0 = if asset.component.mask[i] {
                        [90, 190, 110]
                    } else if asset.topdown.obstacle[i] {
                        [40, 40, 48]
                    } else if asset.topdown.floor[i] {
                        [200, 200, 200]
                    } else {
                        [0, 0, 0]
                    };
                }
                let mut png = Vec::new();
                img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
                crate::write_atomic(&dir.join(format!("{}.png", e.id)), &png)?;
            }
            let b = asset.scene.bounds();
            Ok(Row {
                id: e.id.clone(),
                triangles: asset.scene.triangles().len(),
                size: b.size().to_array(),
                floor_y: asset.topdown.floor_y,
                explorable_m2: asset.component.area_m2,
            })
        })
        .collect();
    println!("| scene | triangles | size x, y, z (m) | floor y (m) | explorable (m2) |");
    println!("|---|---|---|---|---|");
    let mut failed = 0;
    for r in rows {
        match r {
            Ok(r) => println!(
                "| {} | {} | {:.1} x {:.1} x {:.1} | {:.2} | {:.1} |",
                r.id, r.triangles, r.size[0], r.size[1], r.size[2], r.floor_y, r.explorable_m2
            ),
            Err(e) => {
                failed += 1;
                eprintln!("error: {e:#}");
            }
        }
    }
    println!(
        "\n{} scenes in {} / {}",
        entries.len(),
        ds.name,
        a.split.name()
    );
    if let Some(m) = &a.manifest {
        crate::write_atomic(m, ds.to_json().as_bytes())?;
    }
    if failed > 0 {
        anyhow::bail!("{failed} scenes failed to load");
    }
    Ok(())
}
