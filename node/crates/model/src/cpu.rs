//! What the host CPU offers inference, read from `/proc/cpuinfo` (Linux).
//!
//! bf16 only pays on a CPU with the instructions: elsewhere libtorch emulates it, and on the
//! 2-core AMD EPYC of the README's benchmarks a bf16 frame took 68 times as long as an f32 one.

/// The host CPU, as far as inference cares.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct CpuInfo {
    /// The first `model name` line; empty where the kernel gives none (most ARM boards).
    pub model: String,
    /// Whether the CPU runs bf16 natively: `avx512_bf16`, `amx_bf16` or `avx_ne_convert` on x86,
    /// `bf16` on aarch64. None where no feature line was found (not Linux, or unreadable).
    pub native_bf16: Option<bool>,
}

/// Feature flags (x86 `flags`, aarch64 `Features`) that give libtorch's oneDNN bf16 kernels.
pub const BF16_FLAGS: [&str; 4] = ["avx512_bf16", "amx_bf16", "avx_ne_convert", "bf16"];

/// How reports print [`CpuInfo::native_bf16`].
pub fn bf16_label(native_bf16: Option<bool>) -> &'static str {
    match native_bf16 {
        Some(true) => "yes",
        Some(false) => "no",
        None => "unknown",
    }
}

impl CpuInfo {
    /// This machine's; both fields empty where `/proc/cpuinfo` cannot be read.
    pub fn here() -> Self {
        match std::fs::read_to_string("/proc/cpuinfo") {
            Ok(text) => Self::parse(&text),
            Err(_) => CpuInfo {
                model: String::new(),
                native_bf16: None,
            },
        }
    }

    /// From the text of `/proc/cpuinfo`. Only the first processor's lines are read: the
    /// kernel lists the same features for every core of one machine.
    pub fn parse(cpuinfo: &str) -> Self {
        let value = |key: &str| {
            cpuinfo.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == key).then(|| v.trim().to_string())
            })
        };
        let features = value("flags").or_else(|| value("Features"));
        CpuInfo {
            model: value("model name").unwrap_or_default(),
            native_bf16: features
                .map(|f| f.split_whitespace().any(|flag| BF16_FLAGS.contains(&flag))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPYC: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n\
        flags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_vnni\n\nprocessor\t: 1\n";
    const SAPPHIRE: &str = "model name\t: Intel(R) Xeon(R) Platinum 8480+\n\
        flags\t\t: avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n";
    const GRAVITON3: &str = "processor\t: 0\nBogoMIPS\t: 2100.00\n\
        Features\t: fp asimd sve bf16 i8mm\n";

    #[test]
    fn a_cpu_without_bf16_instructions_is_told_from_one_with_them() {
        let epyc = CpuInfo::parse(EPYC);
        assert_eq!(epyc.model, "AMD EPYC 7B13");
        assert_eq!(epyc.native_bf16, Some(false));
        assert_eq!(CpuInfo::parse(SAPPHIRE).native_bf16, Some(true));
        let graviton = CpuInfo::parse(GRAVITON3);
        assert_eq!(graviton.native_bf16, Some(true));
        assert_eq!(graviton.model, "");
    }

    #[test]
    fn a_flag_that_only_contains_bf16_does_not_count() {
        let info = CpuInfo::parse("flags : avx512_bf16x avx512bf\n");
        assert_eq!(info.native_bf16, Some(false));
    }

    #[test]
    fn without_a_feature_line_nothing_is_claimed() {
        assert_eq!(CpuInfo::parse("model name : something\n").native_bf16, None);
        assert_eq!(CpuInfo::parse("").native_bf16, None);
    }
}
