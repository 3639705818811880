//! Runtime CPU dispatch for the scalar hot loops.
//!
//! Wheels target baseline x86-64 (SSE2), where nalgebra's small fixed-size products compile
//! to separate multiplies and adds plus many register copies. A hot loop therefore has a
//! twin (`with_avx2_twin!`): an `unsafe fn` with `#[target_feature(enable = "avx2,fma")]`
//! that calls the loop, itself `#[inline(always)]` so that it (and nalgebra's products in
//! it) compiles inside the feature-enabled frame; the macro's dispatcher picks the twin
//! when `fma_available()`. The gain is the
//! VEX encoding (three-operand instructions, no register copies): Rust never contracts
//! `a * b + c` into a fused multiply-add, so the twin's results are bit-identical to the
//! baseline build's.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

static BASELINE_ONLY: AtomicBool = AtomicBool::new(false);

/// Tests: makes `fma_available` false, so every hot loop runs its baseline build (the
/// twins must give identical results; `tests/ba.rs` checks it).
#[doc(hidden)]
pub fn set_baseline_only(on: bool) {
    BASELINE_ONLY.store(on, Ordering::Relaxed);
}

/// Whether this CPU has AVX2 and FMA (and the twins are not switched off).
pub fn fma_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    !BASELINE_ONLY.load(Ordering::Relaxed)
        && *AVAILABLE.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                false
            }
        })
}

/// Defines a hot function, `#[inline(always)]`; its twin `$twin` compiled for AVX2 + FMA
/// (x86-64 only); and `$dispatch(..)`, which runs the twin when `fma_available()` and the
/// baseline build otherwise.
macro_rules! with_avx2_twin {
    (
        $(#[$attr:meta])*
        fn $name:ident<$(const $g:ident: $gt:ty),*>($($arg:ident: $ty:ty),* $(,)?) $body:block
        twin $twin:ident, dispatch $dispatch:ident;
    ) => {
        $(#[$attr])*
        #[inline(always)]
        fn $name<$(const $g: $gt),*>($($arg: $ty),*) $body

        #[doc = concat!("`", stringify!($name), "` compiled for AVX2 + FMA (see `crate::simd`).")]
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $twin<$(const $g: $gt),*>($($arg: $ty),*) {
            $name::<$($g),*>($($arg),*)
        }

        #[doc = concat!("`", stringify!($name), "`, its AVX2 twin where the CPU has it.")]
        #[allow(clippy::too_many_arguments)]
        #[inline(always)]
        fn $dispatch<$(const $g: $gt),*>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            if $crate::simd::fma_available() {
                // SAFETY: the CPU has AVX2 and FMA (checked just above).
                return unsafe { $twin::<$($g),*>($($arg),*) };
            }
            $name::<$($g),*>($($arg),*)
        }
    };
}
pub(crate) use with_avx2_twin;
