//! Where the towers run: the CPU, or a CUDA GPU through ONNX Runtime's CUDA execution provider.
//!
//! `cuda[:N]` needs the GPU build of ONNX Runtime (`make ort-gpu`: the PyPI `onnxruntime-gpu`
//! wheel's libraries in `.deps/onnxruntime-gpu/lib/`, found as the CPU library is; see
//! [`super::runtime`]), the CUDA and cuDNN libraries it loads, and a GPU. Each missing piece is
//! an error naming it ([`super::ModelError::Device`]); nothing falls back to the CPU.

use std::fmt;
use std::str::FromStr;

/// The highest CUDA device ordinal accepted (`cuda:N`).
pub const MAX_CUDA_DEVICE: u32 = 1023;

/// Where an encoder's ONNX Runtime session runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Device {
    /// ONNX Runtime's CPU execution provider (the default).
    #[default]
    Cpu,
    /// ONNX Runtime's CUDA execution provider on this CUDA device ordinal (`cuda` is 0).
    Cuda(u32),
}

impl Device {
    /// Whether this is a GPU.
    pub fn is_gpu(self) -> bool {
        matches!(self, Device::Cuda(_))
    }
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Device::Cpu => f.write_str("cpu"),
            Device::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl FromStr for Device {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("unknown device {s:?}: expected cpu, cuda or cuda:N");
        match s {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(0)),
            _ => {
                let n = s.strip_prefix("cuda:").ok_or_else(bad)?;
                let n: u32 = n.parse().map_err(|_| bad())?;
                if n > MAX_CUDA_DEVICE {
                    return Err(format!(
                        "device {s:?}: CUDA device {n} is out of range: 0 to {MAX_CUDA_DEVICE}"
                    ));
                }
                Ok(Device::Cuda(n))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_print() {
        assert_eq!("cpu".parse(), Ok(Device::Cpu));
        assert_eq!("cuda".parse(), Ok(Device::Cuda(0)));
        assert_eq!("cuda:3".parse(), Ok(Device::Cuda(3)));
        assert_eq!(Device::Cuda(3).to_string(), "cuda:3");
        assert_eq!(Device::Cpu.to_string(), "cpu");
        for bad in ["gpu", "CUDA", "cuda:", "cuda:x", "cuda:-1", "cuda:0:1", ""] {
            let e = bad.parse::<Device>().unwrap_err();
            assert!(e.contains("expected cpu, cuda or cuda:N"), "{bad}: {e}");
        }
        assert!(
            "cuda:1024"
                .parse::<Device>()
                .unwrap_err()
                .contains("out of range")
        );
    }
}
