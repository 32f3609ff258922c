//! Pair sums binned by distance, for the analyses (velocity correlation C(r)): every unordered
//! pair of a small set (a test square's ~1,000 particles) once, in a double loop whose data
//! stays in cache; numpy needed a temporary per block of rows and four `bincount` passes.

/// Per distance bin, over unordered pairs `i < j`: `sums[0] = sum u_i u_j`, `sums[1] = sum
/// (u_i² + u_j²)/2`, `sums[2] = sum r_ij`, and `counts`. Bin `k` holds `(k − 1/2) w <= r <
/// (k + 1/2) w` (`inv_width = 1/w`); pairs in bin `nb` or beyond are dropped. `pos` holds
/// `dim` coordinates per particle.
pub fn pair_sums(pos: &[f64], dim: usize, u: &[f64], inv_width: f64, nb: usize) -> ([Vec<f64>; 3], Vec<f64>) {
    assert!(dim == 2 || dim == 3, "dimension must be 2 or 3");
    assert_eq!(pos.len(), dim * u.len(), "one u per particle");
    // the dimension as a constant: the coordinate loop unrolls
    if dim == 3 { sums_in::<3>(pos, u, inv_width, nb) } else { sums_in::<2>(pos, u, inv_width, nb) }
}

fn sums_in<const D: usize>(pos: &[f64], u: &[f64], inv_width: f64, nb: usize) -> ([Vec<f64>; 3], Vec<f64>) {
    // one row per bin: [u_i u_j, (u_i² + u_j²)/2, r, count], adjacent in memory
    let mut bins = vec![[0.0f64; 4]; nb];
    let x: Vec<[f64; D]> = pos.chunks_exact(D).map(|c| std::array::from_fn(|a| c[a])).collect();
    // r < r_cut is exactly the pairs whose bin index is below nb
    let r_cut = (nb as f64 - 0.5) / inv_width;
    let r2_cut = r_cut * r_cut * (1.0 + 1e-12); // surely beyond: the margin leaves the edge to `k`
    for (i, (xi, &ui)) in x.iter().zip(u).enumerate() {
        for (xj, &uj) in x[i + 1..].iter().zip(&u[i + 1..]) {
            let mut r2 = 0.0;
            for a in 0..D {
                let d = xi[a] - xj[a];
                r2 += d * d;
            }
            if r2 >= r2_cut {
                continue;
            }
            let r = r2.sqrt();
            let k = (r * inv_width + 0.5) as usize;
            if let Some(b) = bins.get_mut(k) {
                b[0] += ui * uj;
                b[1] += 0.5 * (ui * ui + uj * uj);
                b[2] += r;
                b[3] += 1.0;
            }
        }
    }
    let col = |c: usize| bins.iter().map(|b| b[c]).collect::<Vec<f64>>();
    ([col(0), col(1), col(2)], col(3))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_points_on_a_line_fill_their_bins() {
        // distances 1, 2 and 3 with bins of width 1 centred on 0, 1, 2, 3
        let pos = [0.0, 0.0, 1.0, 0.0, 3.0, 0.0];
        let u = [1.0, 2.0, 3.0];
        let (s, c) = pair_sums(&pos, 2, &u, 1.0, 4);
        assert_eq!(c, vec![0.0, 1.0, 1.0, 1.0]);
        assert_eq!(s[0], vec![0.0, 2.0, 6.0, 3.0]);
        assert_eq!(s[1], vec![0.0, 2.5, 6.5, 5.0]);
        assert_eq!(s[2], vec![0.0, 1.0, 2.0, 3.0]);
        // a last bin that ends at 2.5 drops the pair 3 apart
        let (_, c) = pair_sums(&pos, 2, &u, 1.0, 3);
        assert_eq!(c, vec![0.0, 1.0, 1.0]);
    }
}
