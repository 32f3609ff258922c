//! Lanes of f64 for the contact law: one generic law (`contact::law`) runs on a plain `f64`
//! (the scalar path, walls), on four AVX2 lanes or on eight AVX-512 lanes.
//!
//! Every operation here is a single IEEE operation per lane (add, sub, mul, div, sqrt, sign
//! flip, |x|, compare, select), with no fused multiply-add, so a lane computes exactly what the
//! scalar code computes from the same inputs in the same order: all paths are bit-identical.
//!
//! The x86 types wrap `std::arch` intrinsics in `#[inline(always)]` methods; they must only
//! be used inside functions compiled with the matching `#[target_feature]` (the kernel's entry
//! points), which is where the intrinsics get inlined.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// A vector of `LANES` f64 with the operations the contact law needs.
pub trait Lanes:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> + Neg<Output = Self>
{
    const LANES: usize;
    type Mask: Copy;
    fn splat(x: f64) -> Self;
    /// Load `LANES` values from `p[0..LANES]`.
    ///
    /// # Safety
    /// `p` must be valid for `LANES` reads.
    unsafe fn load(p: *const f64) -> Self;
    /// # Safety
    /// `p` must be valid for `LANES` writes.
    unsafe fn store(self, p: *mut f64);
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    /// `self > o` (false where either is NaN, as the scalar `>`).
    fn gt(self, o: Self) -> Self::Mask;
    /// `self != o` (true where either is NaN, as the scalar `!=`).
    fn ne(self, o: Self) -> Self::Mask;
    fn and(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    fn and_not(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// `m ? a : b` per lane.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
}

impl Lanes for f64 {
    const LANES: usize = 1;
    type Mask = bool;
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    unsafe fn load(p: *const f64) -> Self {
        *p
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f64) {
        *p = self
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn gt(self, o: Self) -> bool {
        self > o
    }
    #[inline(always)]
    #[allow(clippy::float_cmp)]
    fn ne(self, o: Self) -> bool {
        self != o
    }
    #[inline(always)]
    fn and(a: bool, b: bool) -> bool {
        a && b
    }
    #[inline(always)]
    fn and_not(a: bool, b: bool) -> bool {
        a && !b
    }
    #[inline(always)]
    fn select(m: bool, a: Self, b: Self) -> Self {
        if m {
            a
        } else {
            b
        }
    }
}

/// Arithmetic operators of a lane type from one intrinsic each.
macro_rules! lane_ops {
    ($t:ident, $add:path, $sub:path, $mul:path, $div:path, $neg:expr) => {
        impl Add for $t {
            type Output = $t;
            #[inline(always)]
            fn add(self, o: $t) -> $t {
                unsafe { $t($add(self.0, o.0)) }
            }
        }
        impl Sub for $t {
            type Output = $t;
            #[inline(always)]
            fn sub(self, o: $t) -> $t {
                unsafe { $t($sub(self.0, o.0)) }
            }
        }
        impl Mul for $t {
            type Output = $t;
            #[inline(always)]
            fn mul(self, o: $t) -> $t {
                unsafe { $t($mul(self.0, o.0)) }
            }
        }
        impl Div for $t {
            type Output = $t;
            #[inline(always)]
            fn div(self, o: $t) -> $t {
                unsafe { $t($div(self.0, o.0)) }
            }
        }
        impl Neg for $t {
            type Output = $t;
            #[inline(always)]
            fn neg(self) -> $t {
                // flip the sign bit (as the scalar `-x`, also for zeros)
                #[allow(clippy::redundant_closure_call)]
                unsafe {
                    $t(($neg)(self.0))
                }
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
pub use x86::{F64x4, F64x8};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use std::arch::x86_64::*;

    /// Four lanes in an AVX register (the kernel enables `avx2`).
    #[derive(Clone, Copy)]
    pub struct F64x4(pub __m256d);

    lane_ops!(F64x4, _mm256_add_pd, _mm256_sub_pd, _mm256_mul_pd, _mm256_div_pd,
              |x| _mm256_xor_pd(x, _mm256_set1_pd(-0.0)));

    impl Lanes for F64x4 {
        const LANES: usize = 4;
        type Mask = __m256d;
        #[inline(always)]
        fn splat(x: f64) -> Self {
            unsafe { F64x4(_mm256_set1_pd(x)) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f64) -> Self {
            F64x4(_mm256_loadu_pd(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f64) {
            _mm256_storeu_pd(p, self.0)
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { F64x4(_mm256_sqrt_pd(self.0)) }
        }
        #[inline(always)]
        fn abs(self) -> Self {
            unsafe { F64x4(_mm256_andnot_pd(_mm256_set1_pd(-0.0), self.0)) }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> __m256d {
            unsafe { _mm256_cmp_pd::<_CMP_GT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn ne(self, o: Self) -> __m256d {
            unsafe { _mm256_cmp_pd::<_CMP_NEQ_UQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn and(a: __m256d, b: __m256d) -> __m256d {
            unsafe { _mm256_and_pd(a, b) }
        }
        #[inline(always)]
        fn and_not(a: __m256d, b: __m256d) -> __m256d {
            unsafe { _mm256_andnot_pd(b, a) }
        }
        #[inline(always)]
        fn select(m: __m256d, a: Self, b: Self) -> Self {
            unsafe { F64x4(_mm256_blendv_pd(b.0, a.0, m)) }
        }
    }

    /// Eight lanes in an AVX-512 register (the kernel enables `avx512f`).
    #[derive(Clone, Copy)]
    pub struct F64x8(pub __m512d);

    lane_ops!(F64x8, _mm512_add_pd, _mm512_sub_pd, _mm512_mul_pd, _mm512_div_pd,
              |x| _mm512_castsi512_pd(_mm512_xor_si512(_mm512_castpd_si512(x), _mm512_set1_epi64(i64::MIN))));

    impl Lanes for F64x8 {
        const LANES: usize = 8;
        type Mask = __mmask8;
        #[inline(always)]
        fn splat(x: f64) -> Self {
            unsafe { F64x8(_mm512_set1_pd(x)) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f64) -> Self {
            F64x8(_mm512_loadu_pd(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f64) {
            _mm512_storeu_pd(p, self.0)
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { F64x8(_mm512_sqrt_pd(self.0)) }
        }
        #[inline(always)]
        fn abs(self) -> Self {
            unsafe { F64x8(_mm512_abs_pd(self.0)) }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> __mmask8 {
            unsafe { _mm512_cmp_pd_mask::<_CMP_GT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn ne(self, o: Self) -> __mmask8 {
            unsafe { _mm512_cmp_pd_mask::<_CMP_NEQ_UQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn and(a: __mmask8, b: __mmask8) -> __mmask8 {
            a & b
        }
        #[inline(always)]
        fn and_not(a: __mmask8, b: __mmask8) -> __mmask8 {
            a & !b
        }
        #[inline(always)]
        fn select(m: __mmask8, a: Self, b: Self) -> Self {
            unsafe { F64x8(_mm512_mask_blend_pd(m, b.0, a.0)) }
        }
    }
}
