//! What libtorch this build runs on: version, threads, CUDA.

use std::fmt;

/// The libtorch runtime as seen by this process.
#[derive(Debug, Clone)]
pub struct TorchInfo {
    /// Whether this binary was built with the `cuda` feature (libtorch_cuda force-linked).
    pub cuda_feature: bool,
    pub cuda_available: bool,
    pub cudnn_available: bool,
    pub cuda_devices: i64,
    /// Intra-op CPU threads libtorch uses.
    pub cpu_threads: i32,
    /// Whether the CPU runs bf16 natively ([`crate::cpu::CpuInfo`]); None: unknown.
    pub cpu_native_bf16: Option<bool>,
    /// Result of a small tensor computation on the default device, to prove the library works.
    pub smoke_test: f64,
}

impl TorchInfo {
    pub fn probe() -> Self {
        let device = tch::Device::cuda_if_available();
        let t = tch::Tensor::arange(10, (tch::Kind::Float, device));
        let smoke_test = (&t * &t).sum(tch::Kind::Double).double_value(&[]);
        TorchInfo {
            cuda_feature: cfg!(feature = "cuda"),
            cuda_available: tch::Cuda::is_available(),
            cudnn_available: tch::Cuda::cudnn_is_available(),
            cuda_devices: tch::Cuda::device_count(),
            cpu_threads: tch::get_num_threads(),
            cpu_native_bf16: crate::cpu::CpuInfo::here().native_bf16,
            smoke_test,
        }
    }
}

impl fmt::Display for TorchInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "defnet {}", env!("CARGO_PKG_VERSION"))?;
        writeln!(
            f,
            "tch: 0.24.0 (torch-sys checked libtorch 2.11.0 at build time)"
        )?;
        writeln!(f, "cuda feature: {}", self.cuda_feature)?;
        writeln!(f, "cuda available: {}", self.cuda_available)?;
        writeln!(f, "cudnn available: {}", self.cudnn_available)?;
        writeln!(f, "cuda devices: {}", self.cuda_devices)?;
        writeln!(f, "cpu threads: {}", self.cpu_threads)?;
        let hint = match self.cpu_native_bf16 {
            Some(false) => " (emulated: use f32 on this CPU)",
            _ => "",
        };
        let bf16 = crate::cpu::bf16_label(self.cpu_native_bf16);
        writeln!(f, "cpu native bf16: {bf16}{hint}")?;
        write!(
            f,
            "smoke test (sum of squares 0..9 = 285): {}",
            self.smoke_test
        )
    }
}
