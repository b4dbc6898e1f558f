//! Small dense linear algebra for load-time work: f64 on F x F matrices (F = 70) for the PLU products
//! and inverses and orthogonal initialisation, and the transpose every packed layout starts from.
//! Row-major throughout (f64 matrices as `Vec<f64>` of n*n).

/// C = A B for n x n matrices.
pub fn matmul(a: &[f64], b: &[f64], n: usize) -> Vec<f64> {
    let mut c = vec![0.0; n * n];
    for i in 0..n {
        for k in 0..n {
            let aik = a[i * n + k];
            if aik == 0.0 {
                continue;
            }
            let (brow, crow) = (&b[k * n..(k + 1) * n], &mut c[i * n..(i + 1) * n]);
            for j in 0..n {
                crow[j] += aik * brow[j];
            }
        }
    }
    c
}

/// Inverse of a lower-triangular matrix (forward substitution against the identity).
pub fn invert_lower(l: &[f64], n: usize) -> Vec<f64> {
    let mut inv = vec![0.0; n * n];
    for col in 0..n {
        for i in col..n {
            let mut s = if i == col { 1.0 } else { 0.0 };
            for k in col..i {
                s -= l[i * n + k] * inv[k * n + col];
            }
            inv[i * n + col] = s / l[i * n + i];
        }
    }
    inv
}

/// Inverse of an upper-triangular matrix (back substitution against the identity).
pub fn invert_upper(u: &[f64], n: usize) -> Vec<f64> {
    let mut inv = vec![0.0; n * n];
    for col in 0..n {
        for i in (0..=col).rev() {
            let mut s = if i == col { 1.0 } else { 0.0 };
            for k in (i + 1)..=col {
                s -= u[i * n + k] * inv[k * n + col];
            }
            inv[i * n + col] = s / u[i * n + i];
        }
    }
    inv
}

/// LU decomposition with partial pivoting, in `torch.linalg.lu`'s convention A = P L U
/// (P a permutation matrix, L unit lower, U upper). Returns (P, L, U).
pub fn lu(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut u = a.to_vec();
    let mut l = vec![0.0; n * n];
    let mut rows: Vec<usize> = (0..n).collect();
    for k in 0..n {
        let piv = (k..n)
            .max_by(|&i, &j| u[i * n + k].abs().total_cmp(&u[j * n + k].abs()))
            .unwrap_or(k);
        if piv != k {
            for j in 0..n {
                u.swap(k * n + j, piv * n + j);
                l.swap(k * n + j, piv * n + j);
            }
            rows.swap(k, piv);
        }
        let d = u[k * n + k];
        for i in (k + 1)..n {
            let f = if d != 0.0 { u[i * n + k] / d } else { 0.0 };
            l[i * n + k] = f;
            for j in k..n {
                u[i * n + j] -= f * u[k * n + j];
            }
        }
    }
    for i in 0..n {
        l[i * n + i] = 1.0;
    }
    // The rows of P^T A are `rows`; so A = P (L U) with P[rows[i], i] = 1.
    let mut p = vec![0.0; n * n];
    for (i, &r) in rows.iter().enumerate() {
        p[r * n + i] = 1.0;
    }
    (p, l, u)
}

/// A row-major [rows][cols] matrix transposed into [cols][rows] (a PyTorch-layout [out, inp] weight
/// becomes [inp][out], the layout the CPU and WGSL inner loops run along).
pub fn transpose<T: Copy + Default>(a: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut t = vec![T::default(); a.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = a[r * cols + c];
        }
    }
    t
}

/// An orthogonal matrix from a Gaussian one by modified Gram-Schmidt (as `nn.init.orthogonal_`
/// does through QR; the distribution is the same Haar measure up to signs).
pub fn orthogonalize(mut a: Vec<f64>, n: usize) -> Vec<f64> {
    for i in 0..n {
        for j in 0..i {
            let dot: f64 = (0..n).map(|k| a[i * n + k] * a[j * n + k]).sum();
            for k in 0..n {
                a[i * n + k] -= dot * a[j * n + k];
            }
        }
        let norm: f64 = (0..n).map(|k| a[i * n + k].powi(2)).sum::<f64>().sqrt();
        for k in 0..n {
            a[i * n + k] /= norm;
        }
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    #[test]
    fn lu_reconstructs_and_inverses_invert() {
        let n = 5;
        let a: Vec<f64> = (0..n * n)
            .map(|i| ((i * 37 % 11) as f64 - 5.0) / 3.0 + if i % 6 == 0 { 2.0 } else { 0.0 })
            .collect();
        let (p, l, u) = lu(&a, n);
        assert!(close(&matmul(&p, &matmul(&l, &u, n), n), &a, 1e-12));
        let mut eye = vec![0.0; n * n];
        for i in 0..n {
            eye[i * n + i] = 1.0;
        }
        assert!(close(&matmul(&l, &invert_lower(&l, n), n), &eye, 1e-12));
        assert!(close(&matmul(&u, &invert_upper(&u, n), n), &eye, 1e-10));
        let q = orthogonalize(a, n);
        assert!(close(&matmul(&q, &transpose(&q, n, n), n), &eye, 1e-12));
    }
}
