//! Rendered RGB observations, `u8[H,W,3]`, headless on the CPU through
//! mujoco-rs's EGL renderer (Mesa's llvmpipe when there is no GPU), with the
//! visual settings chosen for speed: no shadow map, no multisampling, no
//! reflections, and an offscreen buffer the size of the image. Rows run top
//! to bottom.

use crate::physics::Physics;
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

/// Which image to render.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PixelConfig {
    pub width: usize,
    pub height: usize,
    /// A camera of the model by name or index; `None`: camera 0 when the
    /// model has one (what the Control Suite's pixel wrapper renders), else
    /// MuJoCo's free camera.
    pub camera: Option<String>,
}

impl Default for PixelConfig {
    fn default() -> Self {
        PixelConfig { width: 64, height: 64, camera: None }
    }
}

impl PixelConfig {
    /// `WxH` or `WxH:camera` (e.g. `64x64`, `40x30:egocentric`, `84x84:1`).
    pub fn parse(text: &str) -> Result<PixelConfig, PixelsError> {
        let (size, camera) = match text.split_once(':') {
            Some((s, c)) if !c.is_empty() => (s, Some(c.to_string())),
            Some((s, _)) => (s, None),
            None => (text, None),
        };
        let (w, h) =
            size.split_once('x').ok_or_else(|| PixelsError::Syntax { text: text.into() })?;
        let parse = |v: &str| -> Result<usize, PixelsError> {
            match v.trim().parse::<usize>() {
                Ok(n) if (1..=4096).contains(&n) => Ok(n),
                _ => Err(PixelsError::Size { text: text.into(), size: v.into() }),
            }
        };
        Ok(PixelConfig { width: parse(w)?, height: parse(h)?, camera })
    }
}

/// Why pixels cannot be configured or rendered.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum PixelsError {
    #[error("pixels {text:?}: expected WxH[:camera]")]
    Syntax { text: String },
    #[error("pixels {text:?}: {size:?} is not a size in 1..=4096")]
    Size { text: String, size: String },
    #[error("camera {index} does not exist: {model} has {cameras} cameras")]
    NoCameraIndex { index: usize, model: String, cameras: usize },
    #[error("{why} (cameras: {cameras})")]
    NoCamera { why: String, cameras: String },
    #[error("cannot start the renderer (needs Mesa EGL: scripts/setup.sh): {0}")]
    Renderer(String),
    #[error("render: {0}")]
    Render(String),
}

pub struct Pixels {
    renderer: MjRenderer,
    width: usize,
    height: usize,
}

impl Pixels {
    pub fn new(physics: &mut Physics, config: &PixelConfig) -> Result<Pixels, PixelsError> {
        let ncam = physics.model().ffi().ncam as usize;
        let camera = match &config.camera {
            None if ncam > 0 => MjvCamera::new_fixed(0),
            None => MjvCamera::new_free(physics.model()),
            Some(c) => match c.parse::<usize>() {
                Ok(i) if i < ncam => MjvCamera::new_fixed(i),
                Ok(i) => {
                    return Err(PixelsError::NoCameraIndex {
                        index: i,
                        model: physics.name().into(),
                        cameras: ncam,
                    })
                }
                Err(_) => MjvCamera::new_fixed(physics.camera(c).map_err(|e| {
                    let names: Vec<&str> = (0..ncam)
                        .filter_map(|i| {
                            physics.model().id_to_name(
                                mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_CAMERA,
                                i,
                            )
                        })
                        .collect();
                    PixelsError::NoCamera { why: e.to_string(), cameras: names.join(", ") }
                })?),
            },
        };
        {
            let model = physics.model_mut();
            let vis = model.vis_mut();
            vis.quality.shadowsize = 0;
            vis.quality.offsamples = 0;
            vis.global.offwidth = config.width as i32;
            vis.global.offheight = config.height as i32;
            for r in model.mat_reflectance_mut() {
                *r = 0.0;
            }
        }
        let renderer = MjRenderer::builder()
            .width(config.width as u32)
            .height(config.height as u32)
            .rgb(true)
            .depth(false)
            .camera(camera)
            .build(physics.model())
            .map_err(|e| PixelsError::Renderer(format!("{e:?}")))?;
        Ok(Pixels { renderer, width: config.width, height: config.height })
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }

    /// Renders the current state into `out` (`H·W·3` bytes).
    pub fn render(&mut self, physics: &mut Physics, out: &mut Vec<u8>) -> Result<(), PixelsError> {
        self.renderer
            .sync_data(physics.data_mut())
            .map_err(|e| PixelsError::Render(format!("{e:?}")))?;
        self.renderer.render().map_err(|e| PixelsError::Render(format!("{e:?}")))?;
        let rgb = self
            .renderer
            .rgb_flat()
            .ok_or_else(|| PixelsError::Render("the renderer returned no RGB image".into()))?;
        out.clear();
        out.extend_from_slice(rgb);
        Ok(())
    }
}
