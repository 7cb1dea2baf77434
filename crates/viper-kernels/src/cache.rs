//! The size of this machine's L2 cache, which bounds the im2col tiles (a tile that spills out
//! of L2 is read back from L3 by the GEMM's packing: twice as slow on a 512 KiB-L2 Zen 3 as a
//! tile that fits, `examples/layer_times` on the `cpu` profile's 8→8 weight gradient).

use std::path::Path;
use std::sync::OnceLock;

/// Used where the cache size cannot be read (not Linux, no sysfs): 2 MiB, the L2 of Zen 4
/// and recent Xeons, for which the tiles were first sized.
const FALLBACK_L2_BYTES: usize = 2 << 20;

/// Bytes of one core's L2 cache (data or unified), read once from sysfs.
pub(crate) fn l2_bytes() -> usize {
    static L2: OnceLock<usize> = OnceLock::new();
    *L2.get_or_init(|| {
        l2_from_sysfs(Path::new("/sys/devices/system/cpu/cpu0/cache")).unwrap_or(FALLBACK_L2_BYTES)
    })
}

/// The first level-2 data or unified cache among `dir/index*/` (Linux's cache description).
fn l2_from_sysfs(dir: &Path) -> Option<usize> {
    (0..16).find_map(|i| {
        let index = dir.join(format!("index{i}"));
        let read = |name: &str| std::fs::read_to_string(index.join(name)).ok();
        if read("level")?.trim() != "2" || read("type")?.trim() == "Instruction" {
            return None;
        }
        parse_size(&read("size")?)
    })
}

/// Parses sysfs's cache size notation: `512K`, `2048K`, `1M`, or plain bytes.
fn parse_size(text: &str) -> Option<usize> {
    let text = text.trim();
    let (digits, unit) = match text.char_indices().last()? {
        (i, 'K') => (&text[..i], 1 << 10),
        (i, 'M') => (&text[..i], 1 << 20),
        (i, 'G') => (&text[..i], 1 << 30),
        _ => (text, 1),
    };
    let size = digits.parse::<usize>().ok()?.checked_mul(unit)?;
    (size > 0).then_some(size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_in_sysfs_notation() {
        assert_eq!(parse_size("512K\n"), Some(512 * 1024));
        assert_eq!(parse_size("2048K"), Some(2 * 1024 * 1024));
        assert_eq!(parse_size("1M"), Some(1 << 20));
        assert_eq!(parse_size("65536"), Some(65536));
        for bad in ["", "K", "12Q", "-1K", "0K", "x"] {
            assert_eq!(parse_size(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn the_l2_entry_is_found_among_the_cache_levels() {
        let dir = tempfile::tempdir().unwrap();
        let entry = |i: usize, level: &str, kind: &str, size: &str| {
            let d = dir.path().join(format!("index{i}"));
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("level"), format!("{level}\n")).unwrap();
            std::fs::write(d.join("type"), format!("{kind}\n")).unwrap();
            std::fs::write(d.join("size"), format!("{size}\n")).unwrap();
        };
        entry(0, "1", "Data", "32K");
        entry(1, "1", "Instruction", "32K");
        entry(2, "2", "Unified", "512K");
        entry(3, "3", "Unified", "32768K");
        assert_eq!(l2_from_sysfs(dir.path()), Some(512 * 1024));
        assert_eq!(l2_from_sysfs(&dir.path().join("missing")), None);
    }
}
