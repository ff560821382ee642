//! Rendered observations: shape and dtype, frames that follow the state,
//! determinism for a fixed state, camera selection, any size.

use raed_actors::{Env, EnvConfig, PixelConfig};
use raed_client::schema::DType;

fn env(task: &str, pixels: &str) -> Env {
    Env::new(&EnvConfig::new(task, 3).pixels(PixelConfig::parse(pixels).unwrap())).unwrap()
}

fn frame(env: &Env) -> Vec<u8> {
    env.observation().pixels.clone().expect("a frame")
}

#[test]
fn frames_have_the_schema_shape_and_follow_the_state() {
    let mut e = env("cartpole.swingup", "64x64");
    let f = e.schema();
    let p = f.observation("pixels").expect("pixels field");
    assert_eq!((p.dtype, p.shape.as_slice()), (DType::U8, &[64usize, 64, 3][..]));
    assert!(f.observation("position").is_some(), "state fields stay by default");
    e.reset().unwrap();
    let first = frame(&e);
    assert_eq!(first.len(), 64 * 64 * 3);
    let distinct: std::collections::HashSet<[u8; 3]> =
        first.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    assert!(distinct.len() > 8, "a real image has many colours, got {}", distinct.len());

    // The same state renders the same frame.
    let state = e.physics().integration_state();
    e.refresh_observation().unwrap();
    assert_eq!(frame(&e), first, "rendering twice differs");

    // Move the cart: the frame changes.
    for _ in 0..30 {
        e.step(&[1.0]).unwrap();
    }
    let moved = frame(&e);
    let changed = moved.iter().zip(&first).filter(|(a, b)| a != b).count();
    assert!(changed > 50, "only {changed} bytes changed after moving the cart");

    // Back to the first state: the first frame again.
    e.physics_mut().set_integration_state(&state).unwrap();
    e.physics_mut().after_reset();
    e.refresh_observation().unwrap();
    assert_eq!(frame(&e), first, "the same state rendered a different frame");
}

#[test]
fn sizes_cameras_and_pixels_only() {
    let mut e = env("cartpole.balance", "40x30:1");
    e.reset().unwrap();
    assert_eq!(frame(&e).len(), 40 * 30 * 3);
    assert_eq!(e.schema().observation("pixels").unwrap().shape, vec![30, 40, 3]);
    // Two cameras of the same model see different images.
    let mut other = env("cartpole.balance", "40x30:0");
    other.reset().unwrap();
    other.physics_mut().set_integration_state(&e.physics().integration_state()).unwrap();
    other.physics_mut().after_reset();
    other.refresh_observation().unwrap();
    assert_ne!(frame(&e), frame(&other));
    // By name.
    let named = Env::new(
        &EnvConfig::new("cartpole.balance", 1).pixels(PixelConfig::parse("16x16:fixed").unwrap()),
    );
    assert!(named.is_ok(), "{:?}", named.err().map(|e| e.to_string()));
    // Unknown cameras are refused with the list of cameras.
    let err = Env::new(
        &EnvConfig::new("cartpole.balance", 1).pixels(PixelConfig::parse("16x16:nope").unwrap()),
    )
    .err()
    .expect("unknown camera");
    assert!(err.to_string().contains("fixed"), "{err}");
    // Pixels only.
    let mut cfg = EnvConfig::new("cartpole.balance", 1).pixels(PixelConfig::default());
    cfg.state = false;
    let e = Env::new(&cfg).unwrap();
    let s = e.schema();
    assert_eq!(s.observations.len(), 1);
    assert_eq!(s.observations[0].name, "pixels");
}

#[test]
fn pixel_configs_parse_and_refuse() {
    assert_eq!(
        PixelConfig::parse("84x84").unwrap(),
        PixelConfig { width: 84, height: 84, camera: None }
    );
    assert_eq!(
        PixelConfig::parse("40x30:egocentric").unwrap().camera.as_deref(),
        Some("egocentric")
    );
    for bad in ["", "64", "0x64", "64x", "axb", "99999x2"] {
        assert!(PixelConfig::parse(bad).is_err(), "{bad:?}");
    }
}
