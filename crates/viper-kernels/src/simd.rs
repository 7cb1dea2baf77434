//! Runtime choice of the widest vector unit for the plain-Rust loops: the crate is compiled
//! for baseline x86-64, so without this they run on 4-wide SSE2.

/// Defines `fn $name<T: WithDType>(args)` that calls the `#[inline(always)]` function `$body`
/// from a copy compiled for AVX-512F, or AVX2, when the CPU has it (checked at run time, a
/// cached atomic load), else from a baseline copy. The copies compute the same values: no
/// operation is contracted into an FMA or reordered.
macro_rules! multiversion {
    ($(#[$doc:meta])* $vis:vis fn $name:ident => $body:ident($($arg:ident: $ty:ty),* $(,)?)) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name<T: WithDType>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,avx")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512<T: WithDType>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,avx")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2<T: WithDType>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports AVX-512F, checked just above.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2, checked just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use multiversion;
