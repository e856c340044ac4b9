//! The compute device a command line names: [`parse_device`].

use anyhow::Context as _;
use candle_core::Device;

/// `cpu`, `cuda` / `cuda:N` or `metal` / `metal:N` as a candle [`Device`] (ordinal 0 unless
/// given). A CUDA or Metal device in a binary built without candle's matching feature is an
/// error that says how to rebuild, as is an unknown name.
pub fn parse_device(name: &str) -> anyhow::Result<Device> {
    let (kind, ordinal) = match name.split_once(':') {
        Some((kind, n)) => {
            let n = n
                .parse::<usize>()
                .with_context(|| format!("device `{name}`: `{n}` is not a device number"))?;
            (kind, Some(n))
        }
        None => (name, None),
    };
    let n = ordinal.unwrap_or(0);
    match kind {
        "cpu" if ordinal.is_none() => Ok(Device::Cpu),
        "cuda" => {
            anyhow::ensure!(
                candle_core::utils::cuda_is_available(),
                "device `{name}`: this binary was built without CUDA (rebuild with `--features cuda`)"
            );
            Device::new_cuda(n).with_context(|| format!("cannot open CUDA device {n}"))
        }
        "metal" => {
            anyhow::ensure!(
                candle_core::utils::metal_is_available(),
                "device `{name}`: this binary was built without Metal (candle's `metal` feature)"
            );
            Device::new_metal(n).with_context(|| format!("cannot open Metal device {n}"))
        }
        _ => anyhow::bail!("unknown device `{name}` (cpu, cuda, cuda:N, metal or metal:N)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(name: &str) -> String {
        match parse_device(name) {
            Ok(d) => panic!("`{name}` gave {d:?}"),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn names_and_errors() {
        assert!(parse_device("cpu").unwrap().is_cpu());
        assert!(err("tpu").contains("unknown device `tpu`"));
        assert!(err("cpu:1").contains("unknown device"));
        assert!(err("cuda:x").contains("`x` is not a device number"));
        if !candle_core::utils::cuda_is_available() {
            assert!(err("cuda").contains("built without CUDA"));
            assert!(err("cuda:1").contains("--features cuda"));
        }
        if !candle_core::utils::metal_is_available() {
            assert!(err("metal").contains("built without Metal"));
        }
    }
}
