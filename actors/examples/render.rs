//! Renders a task's frames to PNG files, to look at what a pixel actor sees.
//!
//! `render TASK [WxH[:camera]] [STEPS] [OUT_PREFIX]` resets the task
//! (seed 0), takes STEPS random actions and writes `OUT_PREFIX-first.png`
//! and `OUT_PREFIX-last.png`.

use mujoco_rs::renderer::png;
use raed_actors::{Env, EnvConfig, PixelConfig};
use std::io::BufWriter;

fn save(path: &str, rgb: &[u8], w: usize, h: usize) -> anyhow::Result<()> {
    let file = BufWriter::new(std::fs::File::create(path)?);
    let mut enc = png::Encoder::new(file, w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(rgb)?;
    println!("wrote {path}");
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let task = args.get(1).map(String::as_str).unwrap_or("cartpole.swingup");
    let pixels = PixelConfig::parse(args.get(2).map(String::as_str).unwrap_or("64x64"))?;
    let steps: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(50);
    let prefix = args.get(4).cloned().unwrap_or_else(|| task.replace('.', "-"));
    let (w, h) = (pixels.width, pixels.height);
    let mut env = Env::new(&EnvConfig::new(task, 0).pixels(pixels))?;
    env.reset()?;
    save(&format!("{prefix}-first.png"), env.observation().pixels.as_ref().unwrap(), w, h)?;
    let spec = env.action_spec().clone();
    for _ in 0..steps {
        let a: Vec<f64> = (0..spec.len())
            .map(|i| env.random().uniform(spec.minimum[i], spec.maximum[i]))
            .collect();
        env.step(&a)?;
    }
    save(&format!("{prefix}-last.png"), env.observation().pixels.as_ref().unwrap(), w, h)?;
    Ok(())
}
