//! Where tensors live: the compute devices a build supports, chosen by name at run
//! time (`flex`, `libtorch`, `cuda` / `cuda:N`).

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;

/// A compute device by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceKind {
    /// burn's pure-Rust CPU backend (always built).
    Flex,
    /// libtorch on the CPU (feature `tch`).
    Libtorch,
    /// A CUDA GPU through CubeCL (feature `cuda`).
    Cuda(usize),
}

/// A device name that is unknown or not compiled into this build.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    /// Not a device name.
    #[error("unknown device `{0}` (expected flex, libtorch, cuda or cuda:N)")]
    Unknown(String),
    /// A device whose backend this binary was built without.
    #[error("device `{device}` needs a build with `--features {feature}`")]
    NotBuilt {
        /// The requested device.
        device: String,
        /// The cargo feature that provides it.
        feature: &'static str,
    },
}

impl FromStr for DeviceKind {
    type Err = DeviceError;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        match name {
            "flex" | "cpu" => Ok(Self::Flex),
            "libtorch" | "tch" => Ok(Self::Libtorch),
            "cuda" => Ok(Self::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|index| index.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| DeviceError::Unknown(other.to_owned())),
        }
    }
}

impl fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Flex => write!(f, "flex"),
            Self::Libtorch => write!(f, "libtorch"),
            Self::Cuda(index) => write!(f, "cuda:{index}"),
        }
    }
}

impl DeviceKind {
    /// The burn device, failing if this build lacks its backend.
    pub fn device(self) -> Result<Device, DeviceError> {
        match self {
            Self::Flex => Ok(Device::flex()),
            // burn marks its libtorch backend deprecated; it stays, behind a feature, for the
            // users who run on libtorch.
            #[cfg(feature = "tch")]
            #[allow(deprecated)]
            Self::Libtorch => Ok(Device::libtorch()),
            #[cfg(not(feature = "tch"))]
            Self::Libtorch => Err(DeviceError::NotBuilt { device: self.to_string(), feature: "tch" }),
            #[cfg(feature = "cuda")]
            Self::Cuda(index) => Ok(Device::cuda(index)),
            #[cfg(not(feature = "cuda"))]
            Self::Cuda(_) => Err(DeviceError::NotBuilt { device: self.to_string(), feature: "cuda" }),
        }
    }

    /// Whether this build can run on the device.
    pub fn is_built(self) -> bool {
        self.device().is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_unbuilt_backends_are_named() {
        assert_eq!("cuda:3".parse::<DeviceKind>(), Ok(DeviceKind::Cuda(3)));
        assert_eq!("flex".parse::<DeviceKind>(), Ok(DeviceKind::Flex));
        assert!("tpu".parse::<DeviceKind>().is_err());
        assert!(DeviceKind::Flex.is_built());
        #[cfg(not(feature = "cuda"))]
        assert!(DeviceKind::Cuda(0).device().unwrap_err().to_string().contains("--features cuda"));
    }
}
