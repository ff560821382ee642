//! The agents on a burn backend other than flex: built with `--features
//! wgpu`, `vulkan` or `cuda` and run on the device `RAED_TEST_DEVICE` names
//! (default: `cuda:0`, else `vulkan`, else `wgpu`). `scripts/test.sh` runs
//! them with `--features wgpu`: on a machine without a GPU, on Mesa's
//! software Vulkan driver (lavapipe, from `scripts/setup.sh --test`), where
//! burn's WGSL kernels run (its direct SPIR-V path, `--features vulkan`,
//! crashes lavapipe: docs/LEARNER.md, "Devices"). Each test says SKIPPED
//! with the reason when the device does not open, unless
//! `RAED_TEST_DEVICE_REQUIRED=1` (as `scripts/test.sh` sets it, since its
//! set-up installs lavapipe) makes that a failure; the default build has
//! none of these tests.
#![cfg(any(feature = "cuda", feature = "wgpu", feature = "vulkan"))]

use raed_learner::agent::Agent;
use raed_learner::device::{self, DeviceChoice};
use raed_learner::factory;
use raed_policy::Observation;
use raed_policy::Policy;

mod common;
use common::{features, terminal_batch};

fn choice() -> DeviceChoice {
    match std::env::var("RAED_TEST_DEVICE") {
        Ok(d) => d.parse().expect("RAED_TEST_DEVICE"),
        Err(_) if cfg!(feature = "cuda") => DeviceChoice::Cuda(0),
        Err(_) if cfg!(feature = "vulkan") => DeviceChoice::Vulkan,
        Err(_) => DeviceChoice::Wgpu,
    }
}

/// The test device, or None (SKIPPED, with the reason) when it does not
/// open and `RAED_TEST_DEVICE_REQUIRED` is not `1`.
fn open() -> Option<burn::tensor::Device> {
    match device::open(choice(), 1, 7) {
        Ok(d) => Some(d),
        Err(e) if std::env::var("RAED_TEST_DEVICE_REQUIRED").as_deref() == Ok("1") => {
            panic!("the test device does not open: {e}")
        }
        Err(e) => {
            eprintln!("SKIPPED: {e}");
            None
        }
    }
}

const SMALL: &str = "policy_hidden = [32, 32]\ncritic_hidden = [32, 32]\n";

fn config(algo: &str) -> String {
    let mut c =
        if algo == "bc" { "policy_hidden = [32, 32]\n".to_string() } else { SMALL.to_string() };
    if matches!(algo, "d4pg" | "dmpo" | "crr") {
        c.push_str("[atoms]\nv_min = -5.0\nv_max = 5.0\ncount = 11\n");
    }
    c
}

/// Every agent takes a few updates on the device; every metric is finite.
#[test]
fn every_agent_updates_on_the_device() {
    let Some(dev) = open() else { return };
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    for algo in factory::ALGORITHMS {
        let mut agent = factory::make(algo, &config(algo), f.clone(), &dev)
            .unwrap_or_else(|e| panic!("{algo}: {e}"));
        let b = terminal_batch().to_device(&f, &dev);
        for _ in 0..3 {
            let m = agent.update(&b);
            for (k, v) in m.as_object().unwrap() {
                assert!(
                    v.as_f64().is_some_and(f64::is_finite),
                    "{algo} on {}: metric {k} = {v}",
                    choice()
                );
            }
        }
        assert_eq!(agent.updates(), 3, "{algo}");
    }
}

/// The deterministic action of `agent` on one state (the device's own computation).
fn learner_action(agent: &dyn Agent, dev: &burn::tensor::Device) -> Vec<f32> {
    let x = burn::tensor::Tensor::<2>::from_floats([[0.3, -0.2, 0.9, 1.5, -0.7]], dev);
    agent.deterministic_action(x, None).into_data().convert::<f32>().try_to_vec().unwrap()
}

/// What an actor computes with the agent's exported policy.
fn actor_action(agent: &dyn Agent) -> Vec<f32> {
    let mut obs = Observation::default();
    obs.vector("position", &[0.3, -0.2, 0.9]);
    obs.vector("velocity", &[1.5, -0.7]);
    let spec = raed_policy::ActionSpec { minimum: vec![-1.0; 2], maximum: vec![1.0; 2] };
    let mut p = raed_policy::MlpPolicy::decode(&agent.export_policy().encode())
        .unwrap()
        .bind(&obs, &spec, 0)
        .unwrap();
    let mut a = vec![0.0f32; 2];
    p.act(&obs, false, &mut a);
    a
}

/// A checkpoint written on the CPU loads on the device and one written on
/// the device loads on the CPU: the same weights (the exported policies are
/// byte-equal), and the actors act as the device's learner does.
#[test]
fn checkpoints_move_between_the_cpu_and_the_device_and_the_export_acts_alike() {
    let Some(dev) = open() else { return };
    let cpu = raed_learner::cpu_device(1, 3);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    for algo in ["sac", "d4pg", "dmpo"] {
        let mut on_cpu = factory::make(algo, &config(algo), f.clone(), &cpu).unwrap();
        let b = terminal_batch().to_device(&f, &cpu);
        for _ in 0..5 {
            on_cpu.update(&b);
        }
        let dir = tempfile::tempdir().unwrap();
        on_cpu.save(dir.path()).unwrap();
        let mut on_dev = factory::make(algo, &config(algo), f.clone(), &dev).unwrap();
        on_dev
            .load(dir.path())
            .unwrap_or_else(|e| panic!("{algo}: a CPU checkpoint on {}: {e}", choice()));
        assert_eq!(
            on_dev.export_policy().encode(),
            on_cpu.export_policy().encode(),
            "{algo}: weights differ after the move"
        );
        assert_eq!(on_dev.updates(), 5);
        // Train on the device, then back to the CPU.
        let bd = terminal_batch().to_device(&f, &dev);
        on_dev.update(&bd);
        let back = tempfile::tempdir().unwrap();
        on_dev.save(back.path()).unwrap();
        let mut again = factory::make(algo, &config(algo), f.clone(), &cpu).unwrap();
        again.load(back.path()).unwrap();
        assert_eq!(
            again.export_policy().encode(),
            on_dev.export_policy().encode(),
            "{algo}: a device checkpoint on the CPU"
        );
        // The actors' computation of the exported policy and the device's.
        let (l, a) = (learner_action(on_dev.as_ref(), &dev), actor_action(on_dev.as_ref()));
        for i in 0..2 {
            assert!(
                (l[i] - a[i]).abs() < 1e-5,
                "{algo}: action {i}: device {} actor {}",
                l[i],
                a[i]
            );
        }
    }
}
