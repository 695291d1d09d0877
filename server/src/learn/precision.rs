//! The number format of the update's matmuls: float32, or bfloat16 on CPUs that multiply it
//! natively (Intel AMX-BF16, AVX512-BF16), where libtorch's oneDNN kernels run a
//! 512x256x256 matmul 4.6 times faster than in float32 on this project's machine.
//!
//! What bfloat16 covers, and what stays float32 (measured: see `bf16_and_fp32_updates_agree`
//! in learner/ and the learning comparison in docs/study.md, section 4.3):
//! - bfloat16: the weights as the matmuls read them (a cast of each network's flat float32
//!   tensor, once per use per update), the layer inputs and the activations between layers.
//!   The matmuls accumulate in float32 inside the kernel.
//! - float32: the master weights, their gradients (the cast's backward converts them), Adam's
//!   moments, every network output (cast back before use), so the tanh squashing, the
//!   log-probabilities, the TD targets, the chi-square term and every loss reduction; the soft
//!   target update; acting, evaluation and serving (checkpoints are float32 and act the same
//!   whatever trained them).
use serde::{Deserialize, Serialize};
use tch::{Device, Kind};

use crate::error::{Error, Result};

/// What a job asks for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PrecisionSetting {
    /// bf16 where the CPU multiplies bfloat16 natively, else fp32 (CUDA: fp32).
    #[default]
    Auto,
    Fp32,
    Bf16,
}

/// What an update runs in (float32 by default: what ran before the setting existed).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Fp32,
    Bf16,
}

impl Precision {
    /// The tensor kind of the matmuls' inputs.
    pub fn kind(self) -> Kind {
        match self {
            Self::Fp32 => Kind::Float,
            Self::Bf16 => Kind::BFloat16,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Fp32 => "fp32",
            Self::Bf16 => "bf16",
        }
    }
}

impl PrecisionSetting {
    pub const NAMES: [&str; 3] = ["auto", "fp32", "bf16"];

    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Fp32 => "fp32",
            Self::Bf16 => "bf16",
        }
    }

    /// `auto`, `fp32` or `bf16`; empty means `auto`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "" | "auto" => Ok(Self::Auto),
            "fp32" => Ok(Self::Fp32),
            "bf16" => Ok(Self::Bf16),
            other => Err(Error::invalid(
                "precision",
                format!("{} is not one of auto, fp32, bf16", crate::error::quote(other)),
            )),
        }
    }

    /// The precision to run on `device`, given whether the CPU multiplies bfloat16 natively
    /// (see [`cpu_has_bf16`]). An explicit `bf16` runs bfloat16 anyway (correct everywhere,
    /// slow where emulated).
    pub fn resolve(self, device: Device, cpu_bf16: bool) -> Precision {
        match self {
            Self::Fp32 => Precision::Fp32,
            Self::Bf16 => Precision::Bf16,
            Self::Auto if device == Device::Cpu && cpu_bf16 => Precision::Bf16,
            Self::Auto => Precision::Fp32,
        }
    }
}

/// The environment variable that hides the CPU's bfloat16 instructions from `auto` when set
/// to `off` (to run and test what a machine without them runs).
pub const CPU_BF16_ENV: &str = "CIQL_CPU_BF16";

/// Whether this CPU reports AMX-BF16 or AVX512-BF16 (and `CIQL_CPU_BF16` is not `off`).
pub fn cpu_has_bf16() -> bool {
    if std::env::var(CPU_BF16_ENV).is_ok_and(|v| v == "off") {
        return false;
    }
    cpu_reports_bf16()
}

#[cfg(target_arch = "x86_64")]
fn cpu_reports_bf16() -> bool {
    // AMX-BF16 is CPUID leaf 7 (subleaf 0) EDX bit 22; std's detection macro for it is
    // still unstable. AVX512-BF16 has a stable name.
    let amx_bf16 = (std::arch::x86_64::__cpuid_count(7, 0).edx >> 22) & 1 == 1;
    amx_bf16 || std::arch::is_x86_feature_detected!("avx512bf16")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_reports_bf16() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_runs_bf16_only_where_the_cpu_has_the_instructions() {
        assert_eq!(PrecisionSetting::Auto.resolve(Device::Cpu, true), Precision::Bf16);
        assert_eq!(PrecisionSetting::Auto.resolve(Device::Cpu, false), Precision::Fp32);
        assert_eq!(PrecisionSetting::Auto.resolve(Device::Cuda(0), true), Precision::Fp32);
        assert_eq!(PrecisionSetting::Fp32.resolve(Device::Cpu, true), Precision::Fp32);
        assert_eq!(PrecisionSetting::Bf16.resolve(Device::Cpu, false), Precision::Bf16);
    }

    #[test]
    fn names_parse_and_an_unknown_one_names_the_field() {
        for name in PrecisionSetting::NAMES {
            assert_eq!(PrecisionSetting::parse(name).unwrap().name(), name);
        }
        assert_eq!(PrecisionSetting::parse("").unwrap(), PrecisionSetting::Auto);
        match PrecisionSetting::parse("fp16") {
            Err(Error::InvalidArgument { field, reason }) => {
                assert!(field == "precision" && reason.contains("bf16"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(serde_json::to_string(&PrecisionSetting::Bf16).unwrap(), "\"bf16\"");
    }
}
