//! AVX2 helpers of the spot model's scans (a step's hits, the relaxation's pairs): four
//! candidates' squared distances at a time (eight with AVX-512), summed in the scalar code's
//! order (no fused multiply-add, so all give the same bits), or eight in single precision as a sieve for a
//! double-precision check, and the indices of the ones kept packed to the front (branch-free:
//! whether a candidate is kept is a coin toss).

/// Whether this CPU runs the helpers.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return is_x86_feature_detected!("avx2") && is_x86_feature_detected!("popcnt");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether this CPU runs the eight-wide double-precision helpers (AVX-512 F and VL).
pub fn available512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return available() && is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Bit `l` set where candidate `j + l` (`l < 8`, `j + l < end`) lies at `r² < hi2` from the
/// point `x`: [`within4`] (with `lo2` below zero) eight at a time, the same sums in the same
/// order, so the same candidates.
///
/// # Safety
/// AVX-512 F must be available and every `soa[a]` hold `j + 8` entries.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub unsafe fn within8d<const D: usize>(soa: &[Vec<f64>; 3], j: usize, end: usize, x: &[f64; 3], hi2: f64) -> u32 {
    use std::arch::x86_64::*;
    let sep = |a: usize| _mm512_sub_pd(_mm512_set1_pd(x[a]), _mm512_loadu_pd(soa[a].as_ptr().add(j)));
    let (s0, s1) = (sep(0), sep(1));
    let mut r2 = _mm512_add_pd(_mm512_mul_pd(s0, s0), _mm512_mul_pd(s1, s1));
    if D == 3 {
        let s2 = sep(2);
        r2 = _mm512_add_pd(r2, _mm512_mul_pd(s2, s2));
    }
    let bits = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(r2, _mm512_set1_pd(hi2)) as u32;
    if end - j < 8 { bits & ((1 << (end - j)) - 1) } else { bits }
}

/// Store at `out` the indices `j + l` of the bits `l` set in `bits` (`< 256`), in order;
/// returns how many. Writes eight entries whatever `bits` says.
///
/// # Safety
/// AVX-512 F and VL must be available and `out` valid for eight writes.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub unsafe fn compress8(j: u32, bits: u32, out: *mut u32) -> usize {
    use std::arch::x86_64::*;
    let lanes = _mm256_add_epi32(_mm256_set1_epi32(j as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
    // the register form: the memory form of vpcompressd is slow on some cores (Zen 4)
    _mm256_storeu_si256(out as *mut __m256i, _mm256_maskz_compress_epi32(bits as u8, lanes));
    bits.count_ones() as usize
}

/// Bit `l` set where candidate `j + l` (`l < 4`, `j + l < end`) lies at `lo2 < r² < hi2` from
/// the point `x`, with `r²` the sum of the first `D` coordinates' squared differences.
///
/// # Safety
/// AVX2 must be available and every `soa[a]` hold `j + 4` entries.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub unsafe fn within4<const D: usize>(soa: &[Vec<f64>; 3], j: usize, end: usize, x: &[f64; 3], lo2: f64, hi2: f64) -> u32 {
    use std::arch::x86_64::*;
    let sep = |a: usize| _mm256_sub_pd(_mm256_set1_pd(x[a]), _mm256_loadu_pd(soa[a].as_ptr().add(j)));
    let (s0, s1) = (sep(0), sep(1));
    let mut r2 = _mm256_add_pd(_mm256_mul_pd(s0, s0), _mm256_mul_pd(s1, s1));
    if D == 3 {
        let s2 = sep(2);
        r2 = _mm256_add_pd(r2, _mm256_mul_pd(s2, s2));
    }
    let hit = _mm256_and_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(r2, _mm256_set1_pd(hi2)),
                            _mm256_cmp_pd::<_CMP_GT_OQ>(r2, _mm256_set1_pd(lo2)));
    let bits = _mm256_movemask_pd(hit) as u32;
    if end - j < 4 { bits & ((1 << (end - j)) - 1) } else { bits }
}

/// Bit `l` set where candidate `j + l` (`l < 8`, `j + l < end`) lies at `0 < r² < hi2` from the
/// point `x`, in single precision: eight at a time, for a scan that then checks each candidate
/// found in double precision (with `hi2` a little over the double-precision bound, it finds
/// every candidate that check accepts).
///
/// # Safety
/// AVX2 must be available and every `soa[a]` hold `j + 8` entries.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub unsafe fn within8<const D: usize>(soa: &[Vec<f32>; 3], j: usize, end: usize, x: &[f32; 3], hi2: f32) -> u32 {
    use std::arch::x86_64::*;
    let sep = |a: usize| _mm256_sub_ps(_mm256_set1_ps(x[a]), _mm256_loadu_ps(soa[a].as_ptr().add(j)));
    let (s0, s1) = (sep(0), sep(1));
    let mut r2 = _mm256_add_ps(_mm256_mul_ps(s0, s0), _mm256_mul_ps(s1, s1));
    if D == 3 {
        let s2 = sep(2);
        r2 = _mm256_add_ps(r2, _mm256_mul_ps(s2, s2));
    }
    let hit = _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(r2, _mm256_set1_ps(hi2)),
                            _mm256_cmp_ps::<_CMP_GT_OQ>(r2, _mm256_setzero_ps()));
    let bits = _mm256_movemask_ps(hit) as u32;
    if end - j < 8 { bits & ((1 << (end - j)) - 1) } else { bits }
}

/// Store at `out` the indices `j + l` of the bits `l` set in `bits` (`< 16`), in order;
/// returns how many. Writes four entries whatever `bits` says.
///
/// # Safety
/// AVX2 must be available and `out` valid for four writes.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub unsafe fn compress4(j: u32, bits: u32, out: *mut u32) -> usize {
    use std::arch::x86_64::*;
    // for each mask, the byte shuffle that packs its lanes (of four 32-bit lanes) to the front
    const fn table() -> [[u8; 16]; 16] {
        let mut t = [[0x80u8; 16]; 16];
        let mut m = 0;
        while m < 16 {
            let (mut k, mut l) = (0, 0);
            while l < 4 {
                if m & (1 << l) != 0 {
                    let mut b = 0;
                    while b < 4 {
                        t[m][4 * k + b] = (4 * l + b) as u8;
                        b += 1;
                    }
                    k += 1;
                }
                l += 1;
            }
            m += 1;
        }
        t
    }
    static PACK: [[u8; 16]; 16] = table();
    let lanes = _mm_add_epi32(_mm_set1_epi32(j as i32), _mm_setr_epi32(0, 1, 2, 3));
    let packed = _mm_shuffle_epi8(lanes, _mm_loadu_si128(PACK[bits as usize].as_ptr() as *const __m128i));
    _mm_storeu_si128(out as *mut __m128i, packed);
    bits.count_ones() as usize
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    #[test]
    fn compress4_packs_the_set_lanes_in_order() {
        if !available() {
            return;
        }
        for bits in 0..16u32 {
            let mut out = [99u32; 4];
            let n = unsafe { compress4(10, bits, out.as_mut_ptr()) };
            let want: Vec<u32> = (0..4).filter(|l| bits & (1 << l) != 0).map(|l| 10 + l).collect();
            assert_eq!(&out[..n], &want[..], "bits {bits:04b}");
        }
    }

    #[test]
    fn the_eight_wide_helpers_find_what_the_four_wide_find() {
        if !available512() {
            return;
        }
        for bits in 0..256u32 {
            let mut out = [99u32; 8];
            let n = unsafe { compress8(10, bits, out.as_mut_ptr()) };
            let want: Vec<u32> = (0..8).filter(|l| bits & (1 << l) != 0).map(|l| 10 + l).collect();
            assert_eq!(&out[..n], &want[..], "bits {bits:08b}");
        }
        // candidates on and around the bound, and a NaN (never found)
        let mut rng = crate::rng::Stream::new(7);
        let soa: [Vec<f64>; 3] = std::array::from_fn(|_| (0..64).map(|_| 2.0 * rng.uniform() - 1.0).collect());
        let mut soa = soa;
        soa[1][5] = f64::NAN;
        let x = [0.1, -0.2, 0.05];
        for end in [64, 61, 57] {
            for j in (0..end).step_by(8) {
                let (eight, four) = unsafe {
                    (within8d::<3>(&soa, j, end, &x, 0.5),
                     within4::<3>(&soa, j, end, &x, -1.0, 0.5) | within4::<3>(&soa, (j + 4).min(end), end, &x, -1.0, 0.5) << 4)
                };
                assert_eq!(eight, four, "j {j}, end {end}");
            }
        }
    }
}
