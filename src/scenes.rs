//! `aap scenes generate|info`.

use anyhow::Result;
use clap::Subcommand;
use render::scene::procgen::{generate_scenes, HouseConfig};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum ScenesCmd {
    /// Write N procedural houses (.glb), deterministic from the seed.
    Generate {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 8)]
        count: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 1)]
        min_rooms: usize,
        #[arg(long, default_value_t = 4)]
        max_rooms: usize,
    },
    /// Triangles, bounds, categories and instances of a scene.
    Info {
        scene: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: ScenesCmd) -> Result<()> {
    match cmd {
        ScenesCmd::Generate {
            out,
            count,
            seed,
            min_rooms,
            max_rooms,
        } => {
            if min_rooms == 0 || min_rooms > max_rooms {
                anyhow::bail!(
                    "--min-rooms must be in 1..=--max-rooms (got {min_rooms}..={max_rooms})"
                );
            }
            let cfg = HouseConfig {
                min_rooms,
                max_rooms,
            };
            for p in generate_scenes(&out, count, seed, &cfg)? {
                println!("{}", p.display());
            }
            Ok(())
        }
        ScenesCmd::Info { scene, json } => {
            let info = render::load_scene(&scene)?.info();
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                println!("{}", info.path.display());
                println!("  triangles  {}", info.triangles);
                println!("  vertices   {}", info.vertices);
                println!("  textures   {}", info.textures);
                println!("  draw calls {}", info.draw_calls);
                println!(
                    "  bounds     {:?} .. {:?}",
                    info.bounds.min, info.bounds.max
                );
                println!("  instances  {}", info.instances.len());
                for (cat, n) in &info.categories {
                    println!("    {cat:<14} {n}");
                }
            }
            Ok(())
        }
    }
}
