//! Where an agent trains. `cpu` is burn's flex backend (always built, the
//! default); the others are burn's CubeCL backends behind cargo features of
//! this crate, so the default build stays CPU-only and quick:
//!
//! | choice | feature | what |
//! |---|---|---|
//! | `cpu` | (none) | flex, on `--threads` threads |
//! | `cuda`, `cuda:N` | `cuda` | NVIDIA GPU N (0 by default) |
//! | `wgpu` | `wgpu` | the adapter wgpu prefers (a GPU; else a software one) |
//! | `vulkan` | `vulkan` | the same, pinned to Vulkan |
//!
//! The agents, the encoder and checkpoints are the same code on every
//! device: tensors dispatch to the device they live on, and a checkpoint's
//! burnpack files hold plain values, so one written on one device loads on
//! another. A device that is not built in, or cannot run (no driver, no
//! GPU: the backends panic), is refused at start with the reason
//! ([`open`]), never a panic in the middle of a run. A driver that crashes
//! the process instead (Mesa's lavapipe on burn's SPIR-V kernels) still
//! does so, but at start, in [`open`]'s test computation.

use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::fmt;

/// A training device, as `--device` and a study's `device =` spell it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum DeviceChoice {
    #[default]
    Cpu,
    Cuda(usize),
    Wgpu,
    Vulkan,
}

/// Why a device cannot be used.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum DeviceError {
    #[error("unknown device {0:?}: use cpu, cuda, cuda:N, wgpu or vulkan")]
    Unknown(String),
    #[error("device {device}: this build has no {feature} backend (build raed-learner with \
        `--features {feature}`; built in: {built})", built = built_in().join(", "))]
    NotBuilt { device: String, feature: &'static str },
    #[error("device {device} is not available: {why}")]
    Unavailable { device: String, why: String },
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceChoice::Cpu => write!(f, "cpu"),
            DeviceChoice::Cuda(n) => write!(f, "cuda:{n}"),
            DeviceChoice::Wgpu => write!(f, "wgpu"),
            DeviceChoice::Vulkan => write!(f, "vulkan"),
        }
    }
}

impl std::str::FromStr for DeviceChoice {
    type Err = DeviceError;
    fn from_str(s: &str) -> Result<DeviceChoice, DeviceError> {
        let t = s.trim().to_ascii_lowercase();
        Ok(match t.as_str() {
            "cpu" | "flex" => DeviceChoice::Cpu,
            "cuda" | "gpu" => DeviceChoice::Cuda(0),
            "wgpu" => DeviceChoice::Wgpu,
            "vulkan" => DeviceChoice::Vulkan,
            _ => match t.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(n)) => DeviceChoice::Cuda(n),
                _ => return Err(DeviceError::Unknown(s.into())),
            },
        })
    }
}

impl From<DeviceChoice> for String {
    fn from(d: DeviceChoice) -> String {
        d.to_string()
    }
}

impl TryFrom<String> for DeviceChoice {
    type Error = DeviceError;
    fn try_from(s: String) -> Result<DeviceChoice, DeviceError> {
        s.parse()
    }
}

/// The device kinds this build has, by their `--device` names.
pub fn built_in() -> Vec<&'static str> {
    let mut v = vec!["cpu"];
    if cfg!(feature = "cuda") {
        v.push("cuda");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    if cfg!(feature = "vulkan") {
        v.push("vulkan");
    }
    v
}

/// The training device for `choice` (with autodiff, seeded), checked by
/// running a small computation on it: a device that is not built in or
/// cannot run is an error here. `threads` sizes the CPU backend's pool.
pub fn open(choice: DeviceChoice, threads: usize, seed: u64) -> Result<Device, DeviceError> {
    if choice == DeviceChoice::Cpu {
        return Ok(crate::cpu_device(threads, seed));
    }
    let device = backend(choice)?.autodiff();
    probe(&device).map_err(|why| DeviceError::Unavailable { device: choice.to_string(), why })?;
    device.seed(seed);
    Ok(device)
}

/// The backend's device for `choice`, without autodiff; an error when this
/// build lacks its feature.
fn backend(choice: DeviceChoice) -> Result<Device, DeviceError> {
    let _not_built = |feature| DeviceError::NotBuilt { device: choice.to_string(), feature };
    match choice {
        DeviceChoice::Cpu => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        DeviceChoice::Cuda(n) => Ok(Device::cuda(n)),
        #[cfg(not(feature = "cuda"))]
        DeviceChoice::Cuda(_) => Err(_not_built("cuda")),
        #[cfg(feature = "wgpu")]
        DeviceChoice::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "wgpu"))]
        DeviceChoice::Wgpu => Err(_not_built("wgpu")),
        #[cfg(feature = "vulkan")]
        DeviceChoice::Vulkan => Ok(Device::vulkan(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "vulkan"))]
        DeviceChoice::Vulkan => Err(_not_built("vulkan")),
    }
}

/// Runs a small computation on `device` and reads it back; the backends
/// report a missing driver or GPU by panicking on first use, which this
/// turns into its message (the panic hook is silenced meanwhile).
fn probe(device: &Device) -> Result<(), String> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let d = device.clone();
    let got = std::panic::catch_unwind(move || {
        let t = Tensor::<1>::from_floats([1.0, 2.0, 3.0], &d);
        (t * 2.0).sum().into_scalar::<f32>()
    });
    std::panic::set_hook(hook);
    match got {
        Ok(v) if (v - 12.0).abs() < 1e-4 => Ok(()),
        Ok(v) => Err(format!("a test sum came back as {v}, not 12")),
        Err(e) => Err(e
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "its backend panicked".into())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_and_refuse() {
        assert_eq!("cpu".parse::<DeviceChoice>(), Ok(DeviceChoice::Cpu));
        assert_eq!("cuda".parse::<DeviceChoice>(), Ok(DeviceChoice::Cuda(0)));
        assert_eq!("CUDA:3".parse::<DeviceChoice>(), Ok(DeviceChoice::Cuda(3)));
        assert_eq!("wgpu".parse::<DeviceChoice>(), Ok(DeviceChoice::Wgpu));
        for bad in ["", "tpu", "cuda:", "cuda:x", "cuda:-1"] {
            assert!(matches!(bad.parse::<DeviceChoice>(), Err(DeviceError::Unknown(_))), "{bad:?}");
        }
        for d in
            [DeviceChoice::Cpu, DeviceChoice::Cuda(2), DeviceChoice::Wgpu, DeviceChoice::Vulkan]
        {
            assert_eq!(d.to_string().parse::<DeviceChoice>(), Ok(d));
            assert_eq!(
                serde_json::from_value::<DeviceChoice>(serde_json::to_value(d).unwrap()).unwrap(),
                d
            );
        }
    }

    #[test]
    fn the_cpu_device_opens_and_a_device_not_built_in_is_refused() {
        open(DeviceChoice::Cpu, 1, 0).unwrap();
        #[cfg(not(feature = "cuda"))]
        {
            let e = open(DeviceChoice::Cuda(0), 1, 0).unwrap_err();
            assert!(matches!(e, DeviceError::NotBuilt { feature: "cuda", .. }), "{e}");
            assert!(e.to_string().contains("--features cuda"), "{e}");
        }
    }
}
