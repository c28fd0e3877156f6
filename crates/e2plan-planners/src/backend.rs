//! Where the planners run: burn-flex on the CPU (the default, always built) or, with the
//! `wgpu` Cargo feature, burn's wgpu backend on a GPU (Vulkan, Metal, DX12 or WebGPU; the
//! adapter is wgpu's default choice, `CUBECL_WGPU_DEFAULT_DEVICE` overrides it).
//!
//! The models are written once on burn's device-generic tensors, so the choice is only the
//! device. The kernels of message passing are burn-flex code; on wgpu the same functions run
//! as composed burn operations.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::Result;

/// A compute backend.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Backend {
    /// burn-flex: pure-Rust CPU, every core through rayon.
    #[default]
    Cpu,
    /// burn-wgpu on the default GPU adapter (needs the `wgpu` feature).
    Wgpu,
}

impl Backend {
    /// Whether this build includes the backend.
    pub fn available(self) -> bool {
        match self {
            Self::Cpu => true,
            Self::Wgpu => cfg!(feature = "wgpu"),
        }
    }

    /// The device for inference.
    ///
    /// # Errors
    /// [`crate::Error::Unavailable`] for [`Backend::Wgpu`] in a build without the `wgpu` feature.
    pub fn device(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::flex()),
            #[cfg(feature = "wgpu")]
            Self::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            Self::Wgpu => Err(crate::Error::Unavailable { device: "wgpu" }),
        }
    }

    /// The device for training (the same, with autodiff).
    ///
    /// # Errors
    /// As [`Backend::device`].
    pub fn training_device(self) -> Result<Device> {
        Ok(self.device()?.autodiff())
    }

    /// What `run.json` records.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Cpu => "burn-flex (CPU), autodiff for training",
            Self::Wgpu => "burn-wgpu (GPU), autodiff for training",
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Cpu => "cpu",
            Self::Wgpu => "wgpu",
        })
    }
}

impl FromStr for Backend {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "wgpu" => Ok(Self::Wgpu),
            other => Err(format!("expected a device, cpu or wgpu, found {other:?}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_the_gpu_is_refused_in_one_line_without_the_feature() {
        assert_eq!("cpu".parse::<Backend>(), Ok(Backend::Cpu));
        assert_eq!("wgpu".parse::<Backend>(), Ok(Backend::Wgpu));
        let err = "cuda".parse::<Backend>().unwrap_err();
        assert!(err.contains("cpu or wgpu") && err.contains("cuda"), "{err}");
        assert!(Backend::Cpu.device().is_ok());
        assert_eq!(Backend::Wgpu.available(), cfg!(feature = "wgpu"));
        // The refusal a build without the feature gives, checked in every build (CI's has
        // the feature, where the device is there).
        let msg = crate::Error::Unavailable { device: "wgpu" }.to_string();
        assert!(
            msg.contains("--features wgpu") && !msg.contains('\n'),
            "{msg}"
        );
        match Backend::Wgpu.device() {
            Ok(_) => assert!(Backend::Wgpu.available()),
            Err(e) => assert_eq!(e.to_string(), msg),
        }
    }
}
