//! Running moments, the one formula [`ValueNorm`](crate::ValueNorm) and
//! [`ObsNorm`](crate::ObsNorm) share.

/// Pools a batch of `n` values into running moments of weight `count` (Chan, Golub and
/// LeVeque's parallel update, as Gymnasium's `RunningMeanStd` does it): the batch's mean and
/// population variance, then `mean += delta n / total` and `var = (var count + var_b n +
/// delta^2 count n / total) / total`. The caller adds `n` to its count. An empty batch leaves
/// the moments as they are.
pub(crate) fn pool_moments<I>(mean: &mut f64, var: &mut f64, count: f64, batch: I)
where
    I: Iterator<Item = f64> + Clone,
{
    let n = batch.clone().count() as f64;
    if n == 0.0 {
        return;
    }
    let batch_mean = batch.clone().sum::<f64>() / n;
    let batch_var = batch.map(|x| (x - batch_mean).powi(2)).sum::<f64>() / n;
    pool(mean, var, count, (n, batch_mean, batch_var));
}

/// The moments `(n, mean, population variance)` of each of the `d` columns of `values`
/// (`[rows, d]`, row-major) over every process's rows: sums of the values, then of their
/// squared distances to the whole mean, each summed across the processes. Alone, each
/// column's are [`pool_moments`]' to the bit.
pub(crate) fn column_moments_across(
    values: &[f32],
    d: usize,
    across: &dyn crate::Collective,
) -> Vec<(f64, f64, f64)> {
    let column = |j: usize| values.iter().skip(j).step_by(d).map(|x| f64::from(*x));
    let mut sums: Vec<f64> = vec![(values.len() / d.max(1)) as f64];
    sums.extend((0..d).map(|j| column(j).sum::<f64>()));
    across.sum(&mut sums);
    let n = sums[0];
    let means: Vec<f64> = sums[1..].iter().map(|s| s / n).collect();
    let mut squares: Vec<f64> = (0..d)
        .map(|j| column(j).map(|x| (x - means[j]).powi(2)).sum::<f64>())
        .collect();
    across.sum(&mut squares);
    means
        .into_iter()
        .zip(squares)
        .map(|(m, s)| (n, m, s / n))
        .collect()
}

/// Pools a batch's moments `(n, mean, population variance)` into running moments of weight
/// `count` ([`pool_moments`]' update). An empty batch leaves them as they are.
pub(crate) fn pool(
    mean: &mut f64,
    var: &mut f64,
    count: f64,
    (n, batch_mean, batch_var): (f64, f64, f64),
) {
    if n == 0.0 {
        return;
    }
    let total = count + n;
    let delta = batch_mean - *mean;
    *mean += delta * n / total;
    *var = (*var * count + batch_var * n + delta * delta * count * n / total) / total;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pooling two batches gives the moments of all the values at once.
    #[test]
    fn two_batches_pool_to_the_moments_of_both() {
        let (a, b) = ([1.0, 2.0, 6.0], [-3.0, 4.0]);
        let (mut mean, mut var) = (0.0, 0.0);
        pool_moments(&mut mean, &mut var, 0.0, a.iter().copied());
        pool_moments(&mut mean, &mut var, 3.0, b.iter().copied());
        let all: Vec<f64> = a.iter().chain(&b).copied().collect();
        let m = all.iter().sum::<f64>() / 5.0;
        let v = all.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 5.0;
        assert!(
            (mean - m).abs() < 1e-12 && (var - v).abs() < 1e-12,
            "{mean} {var}"
        );
        pool_moments(&mut mean, &mut var, 5.0, std::iter::empty());
        assert!((mean - m).abs() < 1e-12);
    }
}
