//! The CPU a figure was measured on: its model, cores and clock as the OS reports them, the
//! vector extension each family of runtime-dispatched kernels takes on it, and a measured f32
//! fused multiply-add peak. Benchmarks and `timing.json` record it, so that figures from two
//! machines are never compared as one.

use std::time::Instant;

use pulp::Simd;
use serde::Serialize;

/// The widest vector extension a runtime-dispatched kernel takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SimdLevel {
    /// x86-64-v4: AVX-512 (16 f32 lanes).
    X86V4,
    /// x86-64-v3: AVX2 with FMA (8 f32 lanes).
    X86V3,
    /// Whatever the compiler made of plain loops for the build's baseline target.
    Baseline,
}

impl SimdLevel {
    /// What `pulp::Arch::new().dispatch` runs here: the activations and the proxy search's
    /// bound loops.
    pub fn pulp() -> Self {
        // The very value `dispatch` matches on, so the report cannot drift from what runs.
        #[cfg(target_arch = "x86_64")]
        match pulp::Arch::new() {
            pulp::Arch::V4(_) => return Self::X86V4,
            pulp::Arch::V3(_) => return Self::X86V3,
            _ => {}
        }
        Self::Baseline
    }

    /// What `gemm` (built with its `x86-v4` feature) picks for its f32 microkernels: AVX-512
    /// where the CPU has AVX-512F, else AVX2 with FMA.
    pub fn gemm() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Self::X86V4;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Self::X86V3;
            }
        }
        Self::Baseline
    }
}

/// The vector extension of each kernel family on this CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct KernelLevels {
    /// The U-Net's products (the host passes' GEMMs and Flex's own).
    pub gemm: SimdLevel,
    /// The activations and the proxy search's bounds.
    pub pulp: SimdLevel,
}

/// What the OS says of the CPU, and the kernels' levels on it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CpuReport {
    /// `model name` of `/proc/cpuinfo` (`unknown` where there is none).
    pub model: String,
    /// `cpu family` and `model` of `/proc/cpuinfo`, which name a generation where the model
    /// name is generic (a virtual machine's `AMD EPYC`).
    pub family_model: Option<String>,
    /// Logical cores this process may use.
    pub cores: usize,
    /// `cpu MHz` of the first core in `/proc/cpuinfo`: the clock the OS last saw, not a
    /// guaranteed one.
    pub mhz: Option<f64>,
    /// The kernels' vector extensions.
    pub kernels: KernelLevels,
}

impl CpuReport {
    /// Reads `/proc/cpuinfo` (absent on other systems: the fields it gives stay unknown) and
    /// the kernels' dispatch.
    pub fn detect() -> Self {
        let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        Self::from_cpuinfo(&info)
    }

    fn from_cpuinfo(info: &str) -> Self {
        // The first core's block: every core of these machines reports the same model.
        let field = |name: &str| {
            info.lines().find_map(|line| {
                let (key, value) = line.split_once(':')?;
                (key.trim() == name).then(|| value.trim().to_string())
            })
        };
        let family_model = field("cpu family").zip(field("model")).map(|(f, m)| format!("{f}/{m}"));
        Self {
            model: field("model name").unwrap_or_else(|| "unknown".into()),
            family_model,
            cores: std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
            mhz: field("cpu MHz").and_then(|v| v.parse().ok()),
            kernels: KernelLevels { gemm: SimdLevel::gemm(), pulp: SimdLevel::pulp() },
        }
    }
}

/// Independent accumulators of the peak loop: enough to cover an FMA unit's latency (4 cycles)
/// times the units per core (2) on every CPU here.
const CHAINS: usize = 12;

/// Fused multiply-adds of `iterations` rounds over [`CHAINS`] registers at the widest extension,
/// returning their sum (so that nothing is optimised away) and the FLOPs done.
struct PeakLoop {
    iterations: usize,
}

impl pulp::WithSimd for PeakLoop {
    type Output = (f32, f64);

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> (f32, f64) {
        let lanes = size_of::<S::f32s>() / size_of::<f32>();
        let (a, b) = (simd.splat_f32s(0.999_999), simd.splat_f32s(1e-7));
        let mut acc = [simd.splat_f32s(1.0); CHAINS];
        for _ in 0..self.iterations {
            for v in &mut acc {
                *v = simd.mul_add_f32s(*v, a, b);
            }
        }
        let total = acc.iter().fold(simd.splat_f32s(0.0), |s, v| simd.add_f32s(s, *v));
        let sum = simd.reduce_sum_f32s(total);
        (sum, 2.0 * (lanes * CHAINS * self.iterations) as f64)
    }
}

/// The f32 FMA rate one thread reaches at the widest extension pulp dispatches to, in GFLOP/s:
/// a register-only loop, timed over about `seconds` after a short warm-up. The peak a
/// training step's GFLOP/s is measured against is this times the threads that run at once.
pub fn fma_peak_gflops(seconds: f64) -> f64 {
    let arch = pulp::Arch::new();
    // Warm-up, and a round long enough to time: the clock ramps and the first call pages in.
    let mut iterations = 1 << 16;
    let start = Instant::now();
    std::hint::black_box(arch.dispatch(PeakLoop { iterations }));
    let warm = start.elapsed().as_secs_f64().max(1e-6);
    iterations = ((iterations as f64 * seconds / warm) as usize).max(1 << 16);
    let start = Instant::now();
    let (sum, flops) = arch.dispatch(PeakLoop { iterations });
    let elapsed = start.elapsed().as_secs_f64();
    std::hint::black_box(sum);
    flops / elapsed / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;

    const CPUINFO: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\n\
        model\t\t: 2\nmodel name\t: AMD EPYC\ncpu MHz\t\t: 2596.124\n\nprocessor\t: 1\n\
        cpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\ncpu MHz\t\t: 1800.000\n";

    #[test]
    fn the_first_cores_fields_are_read_and_absent_ones_stay_unknown() {
        let report = CpuReport::from_cpuinfo(CPUINFO);
        assert_eq!(report.model, "AMD EPYC");
        assert_eq!(report.family_model.as_deref(), Some("26/2"));
        assert_eq!(report.mhz, Some(2596.124));
        assert!(report.cores >= 1);
        let bare = CpuReport::from_cpuinfo("");
        assert_eq!((bare.model.as_str(), bare.family_model, bare.mhz), ("unknown", None, None));
    }

    #[test]
    fn the_levels_follow_the_cpus_features() {
        #[cfg(target_arch = "x86_64")]
        {
            let avx512 = std::arch::is_x86_feature_detected!("avx512f");
            assert_eq!(SimdLevel::gemm() == SimdLevel::X86V4, avx512);
            // pulp's V4 needs more of AVX-512 than gemm's AVX-512F, never less.
            if SimdLevel::pulp() == SimdLevel::X86V4 {
                assert!(avx512);
            }
        }
        let json =
            serde_json::to_string(&KernelLevels { gemm: SimdLevel::X86V4, pulp: SimdLevel::X86V3 })
                .unwrap();
        assert_eq!(json, r#"{"gemm":"x86_v4","pulp":"x86_v3"}"#);
    }

    #[test]
    fn the_peak_loop_counts_two_flops_per_lane_and_the_peak_is_finite() {
        let (sum, flops) = pulp::WithSimd::with_simd(PeakLoop { iterations: 10 }, pulp::Scalar);
        assert_eq!(flops, 2.0 * (CHAINS * 10) as f64);
        assert!(sum.is_finite() && sum > 0.0);
        let peak = fma_peak_gflops(0.01);
        assert!(peak.is_finite() && peak > 0.0, "{peak}");
    }
}
