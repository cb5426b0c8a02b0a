//! Global retrieval: PCA reduction of the global descriptor and top-k prior frames
//! (HF-Net section 3.2).
//!
//! On the device, [`Pca::project`] and [`top_k`] borrow everything (model and reference
//! descriptors come straight from the mmapped map) and never allocate. [`fit_pca`] runs on
//! the host, in the map compiler.

use crate::matching::{DbDescriptors, MatchError, dot_centred};
use nalgebra::{DMatrix, SymmetricEigen};

/// Most prior frames retrieval can return; also bounds places and frames per place in
/// covisibility clustering. HF-Net retrieves 10.
pub const MAX_PRIORS: usize = 32;

/// Relative eigenvalue below which a principal direction is treated as numerical noise:
/// its direction is arbitrary, so keeping it would only project onto rounding error.
const NEGLIGIBLE_VARIANCE: f64 = 1e-10;
/// Jacobi sweeps allowed before the eigen-decomposition is declared to have failed.
const EIGEN_MAX_ITERATIONS: usize = 100_000;

/// Everything that can be wrong with retrieval input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RetrievalError {
    /// The reference descriptors or the query are malformed.
    #[error(transparent)]
    Descriptors(#[from] MatchError),
    /// More priors asked for than the fixed-capacity output holds.
    #[error("top-k of {requested} priors exceeds the maximum of {max}")]
    TooManyPriors {
        /// Requested k.
        requested: usize,
        /// [`MAX_PRIORS`].
        max: usize,
    },
    /// PCA mean of zero length.
    #[error("PCA mean is empty")]
    EmptyMean,
    /// The basis is not a whole, non-zero number of rows of the mean's length.
    #[error("PCA basis of {basis_len} values is not a non-empty stack of rows of length {dim}")]
    BasisShape {
        /// Values in the basis.
        basis_len: usize,
        /// Input dimension (the mean's length).
        dim: usize,
    },
    /// A slice has the wrong length.
    #[error("{what} has length {got}, expected {expected}")]
    LengthMismatch {
        /// Which argument.
        what: &'static str,
        /// Length given.
        got: usize,
        /// Length required.
        expected: usize,
    },
    /// Requested PCA output dimension of zero.
    #[error("PCA output dimension must be positive")]
    ZeroOutputDimension,
    /// PCA needs two descriptors for one direction of variance.
    #[error("PCA needs at least 2 descriptors, got {0}")]
    NotEnoughSamples(usize),
    /// All descriptors are identical (or not finite): there is no direction to keep.
    #[error("PCA training descriptors have no variance")]
    NoVariance,
    /// The symmetric eigen-solver did not converge.
    #[error("PCA eigen-decomposition of a {0}×{0} matrix did not converge")]
    EigenFailed(usize),
}

/// A retrieved reference frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    /// Row of the reference descriptor matrix (the map's reference image order).
    pub image: u32,
    /// Cosine similarity with the query (dot product of normalised descriptors).
    pub score: f32,
}

/// A PCA projection borrowed from the map: `mean` (length G) and `basis` (k × G rows).
#[derive(Debug, Clone, Copy)]
pub struct Pca<'a> {
    mean: &'a [f32],
    basis: &'a [f32],
    out_dim: usize,
}

impl<'a> Pca<'a> {
    /// Checks that `basis` is a non-empty stack of rows as long as `mean`.
    pub fn new(mean: &'a [f32], basis: &'a [f32]) -> Result<Self, RetrievalError> {
        let dim = mean.len();
        if dim == 0 {
            return Err(RetrievalError::EmptyMean);
        }
        if basis.is_empty() || !basis.len().is_multiple_of(dim) {
            return Err(RetrievalError::BasisShape {
                basis_len: basis.len(),
                dim,
            });
        }
        Ok(Self {
            mean,
            basis,
            out_dim: basis.len() / dim,
        })
    }

    /// Length of the raw global descriptor.
    pub fn in_dim(&self) -> usize {
        self.mean.len()
    }

    /// Length of the projected descriptor.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Centres `x`, projects it onto the basis and L2-normalises the result into `out`,
    /// so that dot products with projected references are cosine similarities.
    ///
    /// A vector with no component in the basis span projects to all zeros (it is equally
    /// similar to every reference, and [`top_k`] then falls back to index order).
    pub fn project(&self, x: &[f32], out: &mut [f32]) -> Result<(), RetrievalError> {
        let dim = self.in_dim();
        if x.len() != dim {
            return Err(RetrievalError::LengthMismatch {
                what: "descriptor to project",
                got: x.len(),
                expected: dim,
            });
        }
        if out.len() != self.out_dim {
            return Err(RetrievalError::LengthMismatch {
                what: "projection output",
                got: out.len(),
                expected: self.out_dim,
            });
        }
        for (value, row) in out.iter_mut().zip(self.basis.chunks_exact(dim)) {
            *value = dot_centred(row, x, self.mean);
        }
        let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm.is_finite() && norm > 0.0 {
            let inverse = 1.0 / norm;
            out.iter_mut().for_each(|v| *v *= inverse);
        } else {
            out.fill(0.0);
        }
        Ok(())
    }
}

/// A fitted PCA, owned, as the map compiler writes it into the map.
#[derive(Debug, Clone, PartialEq)]
pub struct PcaModel {
    /// Mean of the training descriptors (length G).
    pub mean: Vec<f32>,
    /// `out_dim × G` orthonormal rows, by decreasing explained variance.
    pub basis: Vec<f32>,
    /// Number of basis rows actually kept (may be below the requested dimension).
    pub out_dim: usize,
    /// Variance of the training descriptors along each basis row (unbiased, n − 1).
    pub explained_variance: Vec<f32>,
}

impl PcaModel {
    /// Borrowed view for projecting.
    pub fn as_pca(&self) -> Result<Pca<'_>, RetrievalError> {
        Pca::new(&self.mean, &self.basis)
    }
}

/// Fits a PCA to `n` descriptors of `dim` values (row-major), keeping
/// `k = min(out_dim, n − 1, dim)` directions, fewer if the data has fewer directions of
/// non-negligible variance. Host-side; allocates.
///
/// With fewer samples than dimensions (always, for global descriptors) it diagonalises the
/// `n × n` Gram matrix of centred samples instead of the `dim × dim` covariance: both share
/// their non-zero eigenvalues, and each covariance eigenvector is `Xᵀu / √λ`.
///
/// Our scenes have only 6–16 references, so at most 5–15 directions exist. That loses
/// nothing for ranking references by L2 distance: every centred reference lies in the span
/// of those directions, so a query's distance to each reference changes only by the same
/// out-of-span term, and the nearest reference stays the nearest. (After the final
/// L2-normalisation ranking is by angle in the subspace, which is what retrieval compares.)
///
/// Each basis row's sign is fixed so that its largest-magnitude entry is positive, making
/// the model reproducible across runs.
pub fn fit_pca(
    descriptors: &[f32],
    n: usize,
    dim: usize,
    out_dim: usize,
) -> Result<PcaModel, RetrievalError> {
    if dim == 0 {
        return Err(MatchError::ZeroDimension.into());
    }
    if out_dim == 0 {
        return Err(RetrievalError::ZeroOutputDimension);
    }
    let expected = n.checked_mul(dim).ok_or(RetrievalError::LengthMismatch {
        what: "PCA training descriptors",
        got: descriptors.len(),
        expected: usize::MAX,
    })?;
    if descriptors.len() != expected {
        return Err(RetrievalError::LengthMismatch {
            what: "PCA training descriptors",
            got: descriptors.len(),
            expected,
        });
    }
    if n < 2 {
        return Err(RetrievalError::NotEnoughSamples(n));
    }
    let k = out_dim.min(n - 1).min(dim);

    let mut mean = vec![0.0f64; dim];
    for row in descriptors.chunks_exact(dim) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += f64::from(v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let centred =
        DMatrix::<f64>::from_fn(n, dim, |i, j| f64::from(descriptors[i * dim + j]) - mean[j]);
    if !centred.iter().all(|v| v.is_finite()) {
        return Err(RetrievalError::NoVariance);
    }

    let unbiased = (n - 1) as f64;
    // (variance, direction) pairs, largest variance first.
    let components: Vec<(f64, Vec<f64>)> = if n < dim {
        let gram = &centred * centred.transpose();
        let (values, vectors) = sorted_eigen(gram)?;
        let mut out = Vec::with_capacity(k);
        for (index, &lambda) in values.iter().enumerate().take(k) {
            if !is_significant(lambda, values[0]) {
                break;
            }
            let u = vectors.column(index);
            let direction = centred.transpose() * u / lambda.sqrt();
            out.push((lambda / unbiased, direction.iter().copied().collect()));
        }
        out
    } else {
        let covariance = centred.transpose() * &centred / unbiased;
        let (values, vectors) = sorted_eigen(covariance)?;
        let mut out = Vec::with_capacity(k);
        for (index, &lambda) in values.iter().enumerate().take(k) {
            if !is_significant(lambda, values[0]) {
                break;
            }
            out.push((lambda, vectors.column(index).iter().copied().collect()));
        }
        out
    };
    if components.is_empty() {
        return Err(RetrievalError::NoVariance);
    }

    let mut basis_f64: Vec<Vec<f64>> = components.iter().map(|(_, v)| v.clone()).collect();
    orthonormalise(&mut basis_f64);
    let mut basis = Vec::with_capacity(basis_f64.len() * dim);
    for row in &mut basis_f64 {
        fix_sign(row);
        basis.extend(row.iter().map(|&v| v as f32));
    }
    Ok(PcaModel {
        mean: mean.iter().map(|&m| m as f32).collect(),
        basis,
        out_dim: components.len(),
        explained_variance: components
            .iter()
            .map(|(variance, _)| *variance as f32)
            .collect(),
    })
}

fn is_significant(lambda: f64, largest: f64) -> bool {
    largest > 0.0 && lambda > largest * NEGLIGIBLE_VARIANCE
}

/// Eigen-decomposition with eigenvalues sorted in decreasing order (eigenvector columns
/// permuted alike; ties keep solver order, which is deterministic for the same input).
fn sorted_eigen(matrix: DMatrix<f64>) -> Result<(Vec<f64>, DMatrix<f64>), RetrievalError> {
    let size = matrix.nrows();
    let eigen = SymmetricEigen::try_new(matrix, f64::EPSILON, EIGEN_MAX_ITERATIONS)
        .ok_or(RetrievalError::EigenFailed(size))?;
    let mut order: Vec<usize> = (0..size).collect();
    order.sort_by(|&a, &b| {
        eigen.eigenvalues[b]
            .total_cmp(&eigen.eigenvalues[a])
            .then(a.cmp(&b))
    });
    let values = order.iter().map(|&i| eigen.eigenvalues[i]).collect();
    let vectors = DMatrix::from_fn(size, size, |row, col| eigen.eigenvectors[(row, order[col])]);
    Ok((values, vectors))
}

/// Modified Gram-Schmidt, to remove the solver's and the Gram trick's rounding before the
/// rows are stored as f32.
fn orthonormalise(rows: &mut [Vec<f64>]) {
    for i in 0..rows.len() {
        let (done, rest) = rows.split_at_mut(i);
        let row = &mut rest[0];
        for previous in done.iter() {
            let projection: f64 = row.iter().zip(previous).map(|(a, b)| a * b).sum();
            row.iter_mut()
                .zip(previous)
                .for_each(|(a, b)| *a -= projection * b);
        }
        let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm > 0.0 {
            row.iter_mut().for_each(|v| *v /= norm);
        }
    }
}

/// Makes the largest-magnitude entry positive (the first such entry on ties).
fn fix_sign(row: &mut [f64]) {
    let mut pivot = 0.0f64;
    for &v in row.iter() {
        if v.abs() > pivot.abs() {
            pivot = v;
        }
    }
    if pivot < 0.0 {
        row.iter_mut().for_each(|v| *v = -*v);
    }
}

/// Writes the `k` references most similar to `query` into `out` (cleared first), by
/// descending dot product; equal scores keep the lower reference index, and NaN scores rank
/// last. `query` and the references are expected L2-normalised (projected with [`Pca`]).
///
/// `k` larger than [`MAX_PRIORS`] is a configuration error; `k` larger than the number of
/// references returns all of them.
pub fn top_k(
    query: &[f32],
    refs: DbDescriptors<'_>,
    k: usize,
    out: &mut heapless::Vec<Prior, MAX_PRIORS>,
) -> Result<(), RetrievalError> {
    out.clear();
    if k > MAX_PRIORS {
        return Err(RetrievalError::TooManyPriors {
            requested: k,
            max: MAX_PRIORS,
        });
    }
    let dim = query.len();
    let rows = refs.rows(dim)?;
    if k == 0 {
        return Ok(());
    }
    for (image, row) in (0u32..).zip(0..rows) {
        let score = refs.row_dot(query, row, dim);
        let candidate = Prior {
            image,
            score: if score.is_nan() {
                f32::NEG_INFINITY
            } else {
                score
            },
        };
        // Strictly greater: an equal score arrives later, so it has the higher index and loses.
        let position = out
            .iter()
            .position(|kept| candidate.score > kept.score)
            .unwrap_or(out.len());
        if position >= k {
            continue;
        }
        if out.len() == k {
            out.pop();
        }
        // Cannot fail: the length is below k ≤ MAX_PRIORS here.
        if out.push(candidate).is_ok() {
            out[position..].rotate_right(1);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::matching::test_support::{TestRng, allocations_during, normalise, random_unit_rows};
    use half::f16;

    /// `clusters` well-separated centres in `dim` dimensions with `per_cluster` noisy members.
    fn clustered(
        rng: &mut TestRng,
        clusters: usize,
        per_cluster: usize,
        dim: usize,
        noise: f32,
    ) -> Vec<f32> {
        let centres = random_unit_rows(rng, clusters, dim);
        let mut data = Vec::with_capacity(clusters * per_cluster * dim);
        for c in 0..clusters {
            for _ in 0..per_cluster {
                data.extend(
                    centres[c * dim..(c + 1) * dim]
                        .iter()
                        .map(|&v| v * 3.0 + noise * rng.normal()),
                );
            }
        }
        data
    }

    fn nearest_by_l2(query: &[f32], refs: &[f32], dim: usize) -> usize {
        let mut best = (f32::INFINITY, 0);
        for (i, r) in refs.chunks_exact(dim).enumerate() {
            let d: f32 = query.iter().zip(r).map(|(a, b)| (a - b) * (a - b)).sum();
            if d < best.0 {
                best = (d, i);
            }
        }
        best.1
    }

    fn assert_orthonormal(model: &PcaModel, dim: usize) {
        let rows: Vec<&[f32]> = model.basis.chunks_exact(dim).collect();
        assert_eq!(rows.len(), model.out_dim);
        for (i, a) in rows.iter().enumerate() {
            for (j, b) in rows.iter().enumerate() {
                let dot: f32 = a.iter().zip(*b).map(|(x, y)| x * y).sum();
                let expected = if i == j { 1.0 } else { 0.0 };
                assert!((dot - expected).abs() < 1e-4, "rows {i},{j}: {dot}");
            }
        }
    }

    #[test]
    fn projection_preserves_nearest_neighbours_on_clustered_data() {
        let mut rng = TestRng::new(21);
        let dim = 256;
        // 12 references (like our scenes) in 4 clusters; queries are fresh cluster members.
        let refs = clustered(&mut rng, 4, 3, dim, 0.6);
        let model = fit_pca(&refs, 12, dim, 64).unwrap();
        assert_eq!(model.out_dim, 11, "n − 1 directions when n < dim");
        assert_orthonormal(&model, dim);
        let pca = model.as_pca().unwrap();

        let mut projected_refs = vec![0.0f32; 12 * model.out_dim];
        for (r, out) in refs
            .chunks_exact(dim)
            .zip(projected_refs.chunks_exact_mut(model.out_dim))
        {
            pca.project(r, out).unwrap();
        }
        let mut agreed = 0;
        let mut query_rng = TestRng::new(22);
        let queries = {
            let mut q = Vec::new();
            for i in 0..40 {
                let base = i % 12;
                q.extend(
                    refs[base * dim..(base + 1) * dim]
                        .iter()
                        .map(|&v| v + 0.4 * query_rng.normal()),
                );
            }
            q
        };
        let mut priors = heapless::Vec::new();
        let mut projected = vec![0.0f32; model.out_dim];
        for q in queries.chunks_exact(dim) {
            let expected = nearest_by_l2(q, &refs, dim);
            pca.project(q, &mut projected).unwrap();
            top_k(
                &projected,
                DbDescriptors::F32(&projected_refs),
                1,
                &mut priors,
            )
            .unwrap();
            agreed += usize::from(priors[0].image as usize == expected);
        }
        assert_eq!(agreed, 40, "nearest reference must survive projection");
    }

    #[test]
    fn gram_and_covariance_paths_find_the_same_subspace() {
        let mut rng = TestRng::new(5);
        let dim = 12;
        // Rank-3 data plus tiny noise so the top three directions are well defined.
        let factors = random_unit_rows(&mut rng, 3, dim);
        let mut data = Vec::new();
        for _ in 0..30 {
            let (a, b, c) = (4.0 * rng.normal(), 2.0 * rng.normal(), 1.0 * rng.normal());
            for j in 0..dim {
                data.push(
                    a * factors[j]
                        + b * factors[dim + j]
                        + c * factors[2 * dim + j]
                        + 0.01 * rng.normal(),
                );
            }
        }
        let covariance_model = fit_pca(&data, 30, dim, 3).unwrap(); // n ≥ dim
        let gram_model = fit_pca(&data[..10 * dim], 10, dim, 3).unwrap(); // n < dim
        for model in [&covariance_model, &gram_model] {
            assert_orthonormal(model, dim);
            assert!(model.explained_variance.windows(2).all(|w| w[0] >= w[1]));
        }
        // Each Gram direction lies in the covariance subspace: its projection keeps its norm.
        for row in gram_model.basis.chunks_exact(dim) {
            let kept: f32 = covariance_model
                .basis
                .chunks_exact(dim)
                .map(|c| {
                    let d: f32 = c.iter().zip(row).map(|(x, y)| x * y).sum();
                    d * d
                })
                .sum();
            assert!(kept > 0.99, "{kept}");
        }
    }

    #[test]
    fn explained_variance_matches_the_data() {
        // Points on a line along e0 with unit spacing: one direction, variance of 0,1,2,3.
        let dim = 3;
        let data = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 3.0, 0.0, 0.0];
        let model = fit_pca(&data, 4, dim, 3).unwrap();
        assert_eq!(model.out_dim, 1, "degenerate directions are dropped");
        assert!((model.explained_variance[0] - 5.0 / 3.0).abs() < 1e-5);
        assert!(
            (model.basis[0] - 1.0).abs() < 1e-6,
            "sign fixed positive: {:?}",
            model.basis
        );
        assert_eq!(model.mean, vec![1.5, 0.0, 0.0]);
    }

    #[test]
    fn fit_pca_rejects_unusable_input() {
        assert_eq!(
            fit_pca(&[1.0, 2.0], 1, 2, 4).unwrap_err(),
            RetrievalError::NotEnoughSamples(1)
        );
        assert_eq!(
            fit_pca(&[1.0, 2.0, 1.0, 2.0], 2, 2, 4).unwrap_err(),
            RetrievalError::NoVariance
        );
        assert!(matches!(
            fit_pca(&[1.0; 5], 2, 2, 4).unwrap_err(),
            RetrievalError::LengthMismatch { .. }
        ));
        assert_eq!(
            fit_pca(&[1.0; 4], 2, 2, 0).unwrap_err(),
            RetrievalError::ZeroOutputDimension
        );
        assert!(fit_pca(&[1.0, f32::NAN, 0.0, 0.0], 2, 2, 1).is_err());
    }

    #[test]
    fn project_output_is_unit_length_and_checks_lengths() {
        let mut rng = TestRng::new(8);
        let dim = 40;
        let data = clustered(&mut rng, 3, 4, dim, 1.0);
        let model = fit_pca(&data, 12, dim, 5).unwrap();
        let pca = model.as_pca().unwrap();
        let mut out = [0.0f32; 5];
        pca.project(&data[..dim], &mut out).unwrap();
        let norm: f32 = out.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
        // The mean itself has no component: all zeros, not NaN.
        pca.project(&model.mean, &mut out).unwrap();
        assert!(out.iter().all(|&v| v == 0.0));
        assert!(pca.project(&data[..dim - 1], &mut out).is_err());
        assert!(pca.project(&data[..dim], &mut [0.0; 4]).is_err());
        assert!(Pca::new(&model.mean, &model.basis[..dim + 1]).is_err());
        assert!(Pca::new(&[], &[]).is_err());
    }

    #[test]
    fn projection_and_top_k_do_not_allocate() {
        let mut rng = TestRng::new(30);
        let dim = 64;
        let data = clustered(&mut rng, 4, 4, dim, 0.5);
        let model = fit_pca(&data, 16, dim, 8).unwrap();
        let pca = model.as_pca().unwrap();
        let refs_f16: Vec<f16> = data.iter().map(|&v| f16::from_f32(v)).collect();
        let mut projected = [0.0f32; 8];
        let mut priors = heapless::Vec::new();
        let (allocations, ()) = allocations_during(|| {
            pca.project(&data[..dim], &mut projected).unwrap();
            top_k(&data[..dim], DbDescriptors::F16(&refs_f16), 10, &mut priors).unwrap();
        });
        assert_eq!(allocations, 0);
        assert_eq!(priors.len(), 10);
    }

    #[test]
    fn top_k_sorts_by_descending_score_with_index_tie_break() {
        // Scores against (1, 0): 0.2, 0.9, 0.5, 0.9, -1, 0.5.
        let refs = [0.2, 0.0, 0.9, 0.0, 0.5, 0.0, 0.9, 0.0, -1.0, 0.0, 0.5, 0.0];
        let query = [1.0, 0.0];
        let mut out = heapless::Vec::new();
        top_k(&query, DbDescriptors::F32(&refs), 4, &mut out).unwrap();
        let images: Vec<u32> = out.iter().map(|p| p.image).collect();
        assert_eq!(images, vec![1, 3, 2, 5]);
        assert!((out[0].score - 0.9).abs() < 1e-6);
        top_k(&query, DbDescriptors::F32(&refs), 10, &mut out).unwrap();
        assert_eq!(
            out.iter().map(|p| p.image).collect::<Vec<_>>(),
            vec![1, 3, 2, 5, 0, 4]
        );
        top_k(&query, DbDescriptors::F32(&refs), 0, &mut out).unwrap();
        assert!(out.is_empty());
        assert!(matches!(
            top_k(&query, DbDescriptors::F32(&refs), MAX_PRIORS + 1, &mut out),
            Err(RetrievalError::TooManyPriors { .. })
        ));
        assert!(top_k(&query, DbDescriptors::F32(&refs[..3]), 2, &mut out).is_err());
        // A NaN reference ranks below every real score.
        let with_nan = [f32::NAN, 0.0, -0.5, 0.0];
        top_k(&query, DbDescriptors::F32(&with_nan), 2, &mut out).unwrap();
        assert_eq!(out.iter().map(|p| p.image).collect::<Vec<_>>(), vec![1, 0]);
    }

    #[test]
    fn top_k_agrees_across_encodings_and_with_a_full_sort() {
        let mut rng = TestRng::new(4);
        let dim = 96;
        let refs = random_unit_rows(&mut rng, 300, dim);
        let mut query: Vec<f32> = refs[17 * dim..18 * dim]
            .iter()
            .map(|&v| v + 0.1 * rng.normal())
            .collect();
        normalise(&mut query);
        let mut expected: Vec<(f32, u32)> = refs
            .chunks_exact(dim)
            .zip(0u32..)
            .map(|(r, i)| (r.iter().zip(&query).map(|(a, b)| a * b).sum(), i))
            .collect();
        expected.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));

        let refs_f16: Vec<f16> = refs.iter().map(|&v| f16::from_f32(v)).collect();
        let scale = refs.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0;
        let refs_i8: Vec<i8> = refs.iter().map(|v| (v / scale).round() as i8).collect();
        let mut out = heapless::Vec::new();
        top_k(&query, DbDescriptors::F32(&refs), 10, &mut out).unwrap();
        let exact: Vec<u32> = out.iter().map(|p| p.image).collect();
        assert_eq!(
            exact,
            expected.iter().take(10).map(|e| e.1).collect::<Vec<_>>()
        );
        for refs in [
            DbDescriptors::F16(&refs_f16),
            DbDescriptors::I8 {
                data: &refs_i8,
                scale,
            },
        ] {
            top_k(&query, refs, 10, &mut out).unwrap();
            assert_eq!(out[0].image, 17, "{}", refs.encoding());
            assert!((out[0].score - expected[0].0).abs() < 0.02);
        }
    }
}
