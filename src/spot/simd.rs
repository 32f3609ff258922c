//! AVX2 helpers of the spot model's scans (a step's hits, the relaxation's pairs): four
//! candidates' squared distances at a time, summed in the scalar code's order (no fused
//! multiply-add, so both give the same bits), or eight in single precision as a sieve for a
//! double-precision check, and the indices of the ones kept packed to the front (branch-free:
//! whether a candidate is kept is a coin toss).

/// Whether this CPU runs the helpers.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return is_x86_feature_detected!("avx2") && is_x86_feature_detected!("popcnt");
    #[cfg(not(target_arch = "x86_64"))]
    false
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
}
