//! The kernels' one way into the `gemm` crate: f32 matrix products on raw buffers,
//! described by strides, so each call site states its operands' layout once.

pub use gemm::Parallelism;

/// An f32 matrix read in place: element (i, j) lies at `ptr + i * row_stride + j * col_stride`.
#[derive(Clone, Copy)]
pub struct MatRef {
    ptr: *const f32,
    row_stride: usize,
    col_stride: usize,
}

impl MatRef {
    /// A row-major matrix whose rows start `row_stride` elements apart.
    pub fn rows(ptr: *const f32, row_stride: usize) -> MatRef {
        MatRef {
            ptr,
            row_stride,
            col_stride: 1,
        }
    }

    /// A column-major matrix (a row-major one read transposed) whose columns start
    /// `col_stride` elements apart.
    pub fn cols(ptr: *const f32, col_stride: usize) -> MatRef {
        MatRef {
            ptr,
            row_stride: 1,
            col_stride,
        }
    }
}

/// `dst = lhs * rhs`, or `dst += lhs * rhs` when `accumulate`, for an m x k `lhs`, a k x n
/// `rhs` and an m x n row-major `dst` whose rows start `dst_stride` elements apart.
///
/// # Safety
/// Every element the three matrices address at these sizes lies in a live allocation,
/// `dst`'s elements overlap neither operand's, and nothing else reads or writes them
/// during the call.
pub unsafe fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_stride: usize,
    accumulate: bool,
    lhs: MatRef,
    rhs: MatRef,
    parallelism: Parallelism,
) {
    // SAFETY: the caller's contract is gemm's: in-bounds, non-aliased operands.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_stride as isize,
            accumulate,
            lhs.ptr,
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.ptr,
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The product by its definition, element (i, j) of an m x n result.
    fn naive(a: &[f32], b: &[f32], (m, n, k): (usize, usize, usize)) -> Vec<f32> {
        (0..m * n)
            .map(|e| {
                let (i, j) = (e / n, e % n);
                (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum()
            })
            .collect()
    }

    fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
        (0..rows * cols)
            .map(|e| a[(e % rows) * cols + e / rows])
            .collect()
    }

    #[test]
    fn strided_products_match_the_definition() {
        for (m, n, k) in [(1, 1, 1), (3, 5, 7), (17, 33, 9), (64, 48, 32)] {
            let a = crate::testing::values(m * k, (m * k) as u64);
            let b = crate::testing::values(k * n, 7 + n as u64);
            let want = naive(&a, &b, (m, n, k));
            let (at, bt) = (transpose(&a, m, k), transpose(&b, k, n));
            // dst inside a wider buffer: its rows 3 elements apart beyond n.
            let stride = n + 3;
            for (lhs, rhs) in [
                (MatRef::rows(a.as_ptr(), k), MatRef::rows(b.as_ptr(), n)),
                (MatRef::cols(at.as_ptr(), m), MatRef::cols(bt.as_ptr(), k)),
            ] {
                let mut dst = vec![1.0f32; m * stride];
                // SAFETY: operands of the sizes given, dst a separate buffer of m rows.
                unsafe {
                    matmul(
                        (m, n, k),
                        dst.as_mut_ptr(),
                        stride,
                        false,
                        lhs,
                        rhs,
                        Parallelism::None,
                    );
                }
                let mut acc = dst.clone();
                // SAFETY: as above.
                unsafe {
                    matmul(
                        (m, n, k),
                        acc.as_mut_ptr(),
                        stride,
                        true,
                        lhs,
                        rhs,
                        Parallelism::None,
                    );
                }
                for i in 0..m {
                    for j in 0..stride {
                        let (got, twice) = (dst[i * stride + j], acc[i * stride + j]);
                        if j < n {
                            let w = want[i * n + j];
                            assert!((got - w).abs() <= 1e-4 * (1.0 + w.abs()), "{m}x{n}x{k}");
                            assert!((twice - 2.0 * w).abs() <= 2e-4 * (1.0 + w.abs()));
                        } else {
                            // The padding past n columns is left alone.
                            assert_eq!((got, twice), (1.0, 1.0));
                        }
                    }
                }
            }
        }
    }
}
