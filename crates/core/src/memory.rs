//! How much memory a stage may use, checked before the stage starts: a configuration that would
//! not fit stops with an error naming the stage and a setting that fits, instead of being killed
//! by the kernel after an hour.

/// Bytes the system can still give this process: `MemAvailable` of `/proc/meminfo` (Linux), or
/// None where it cannot be read.
pub fn available_bytes() -> Option<u64> {
    kib_field("/proc/meminfo", "MemAvailable:")
}

/// This process's peak resident memory so far (`VmHWM` of `/proc/self/status`), in bytes.
pub fn peak_resident_bytes() -> Option<u64> {
    kib_field("/proc/self/status", "VmHWM:")
}

/// This process's resident memory now (`VmRSS` of `/proc/self/status`), in bytes.
pub fn resident_bytes() -> Option<u64> {
    kib_field("/proc/self/status", "VmRSS:")
}

/// A `Name:   123 kB` line of a /proc file, in bytes.
fn kib_field(file: &str, name: &str) -> Option<u64> {
    let text = std::fs::read_to_string(file).ok()?;
    let line = text.lines().find(|l| l.starts_with(name))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// A memory budget for one run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Budget {
    pub bytes: u64,
}

impl Budget {
    /// `limit` if given, else 90 % of what is available now (or 8 GiB when that cannot be read).
    pub fn new(limit: Option<u64>) -> Budget {
        let bytes = limit.unwrap_or_else(|| available_bytes().map_or(8 << 30, |a| a / 10 * 9));
        Budget { bytes }
    }

    /// Ok if `need` bytes fit; otherwise an error that names the stage, what it needs and `hint`
    /// (a setting that would fit).
    pub fn check(&self, stage: &str, need: u64, hint: &str) -> Result<(), String> {
        if need <= self.bytes {
            return Ok(());
        }
        Err(format!(
            "{stage} needs about {} but {} is available (memory budget); {hint}",
            human_bytes(need),
            human_bytes(self.bytes)
        ))
    }
}

/// `1.5 GB`, `320 MB`, `12 kB` (decimal units).
pub fn human_bytes(b: u64) -> String {
    let b = b as f64;
    if b >= 1e9 {
        format!("{:.1} GB", b / 1e9)
    } else if b >= 1e6 {
        format!("{:.0} MB", b / 1e6)
    } else {
        format!("{:.0} kB", b / 1e3)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budget_refuses_with_the_stage_and_a_hint() {
        let b = Budget { bytes: 1 << 30 };
        assert!(b.check("x", 1 << 20, "").is_ok());
        let e = b.check("descriptor PCA", 8_600_000_000, "use --train-images 1000").unwrap_err();
        assert!(e.contains("descriptor PCA needs about 8.6 GB") && e.contains("1.1 GB") && e.contains("--train-images 1000"), "{e}");
        assert!(available_bytes().is_some_and(|a| a > 0));
        assert!(peak_resident_bytes().is_some_and(|a| a > 0));
    }
}
