//! Minimum-cost assignment with fixed capacity (the Hungarian method in its shortest-augmenting-path
//! form with potentials, Kuhn 1955 / Munkres 1957, O(n^2 m)).
//!
//! `pathfinding::kuhn_munkres` would do the same job but builds its matrix and work vectors on the
//! heap at every call, which the tracker may not do after construction. This solver keeps its
//! matrix and work arrays inline, so one solve allocates nothing.

/// Largest number of rows and of columns.
pub const MAX_ASSIGN: usize = 64;

/// Marks a row left without a column.
pub const UNASSIGNED: usize = usize::MAX;

/// A reusable assignment solver for up to [`MAX_ASSIGN`] x [`MAX_ASSIGN`] costs.
#[derive(Clone, Debug)]
pub struct Hungarian {
    cost: [[f64; MAX_ASSIGN]; MAX_ASSIGN],
    /// Row potentials (1-based; index 0 is the virtual row).
    u: [f64; MAX_ASSIGN + 1],
    /// Column potentials (1-based; index 0 is the virtual column).
    v: [f64; MAX_ASSIGN + 1],
    /// `p[j]` = the 1-based row matched to column j, 0 when none.
    p: [usize; MAX_ASSIGN + 1],
    /// Previous column on the augmenting path.
    way: [usize; MAX_ASSIGN + 1],
    minv: [f64; MAX_ASSIGN + 1],
    used: [bool; MAX_ASSIGN + 1],
}

impl Default for Hungarian {
    fn default() -> Self {
        Self::new()
    }
}

impl Hungarian {
    /// A solver with an all-zero cost matrix.
    pub fn new() -> Self {
        Self {
            cost: [[0.0; MAX_ASSIGN]; MAX_ASSIGN],
            u: [0.0; MAX_ASSIGN + 1],
            v: [0.0; MAX_ASSIGN + 1],
            p: [0; MAX_ASSIGN + 1],
            way: [0; MAX_ASSIGN + 1],
            minv: [0.0; MAX_ASSIGN + 1],
            used: [false; MAX_ASSIGN + 1],
        }
    }

    /// Sets the cost of assigning row `i` to column `j` (both below [`MAX_ASSIGN`]; finite).
    pub fn set(&mut self, i: usize, j: usize, cost: f64) {
        self.cost[i][j] = cost;
    }

    /// Assigns `rows` rows to `cols` columns at minimum total cost (both clamped to
    /// [`MAX_ASSIGN`]); every row gets a distinct column when `rows <= cols`, otherwise every column
    /// gets a distinct row. Writes each row's column, or [`UNASSIGNED`], into `row_to_col`.
    pub fn solve(&mut self, rows: usize, cols: usize, row_to_col: &mut [usize; MAX_ASSIGN]) {
        let rows = rows.min(MAX_ASSIGN);
        let cols = cols.min(MAX_ASSIGN);
        row_to_col.fill(UNASSIGNED);
        if rows == 0 || cols == 0 {
            return;
        }
        // The method needs n <= m: solve the transposed problem when there are more rows.
        let transposed = rows > cols;
        let (n, m) = if transposed {
            (cols, rows)
        } else {
            (rows, cols)
        };
        let cost = |i: usize, j: usize, c: &[[f64; MAX_ASSIGN]; MAX_ASSIGN]| {
            if transposed { c[j][i] } else { c[i][j] }
        };
        self.u[..=n].fill(0.0);
        self.v[..=m].fill(0.0);
        self.p[..=m].fill(0);
        self.way[..=m].fill(0);
        for i in 1..=n {
            self.p[0] = i;
            let mut j0 = 0;
            self.minv[..=m].fill(f64::INFINITY);
            self.used[..=m].fill(false);
            loop {
                self.used[j0] = true;
                let i0 = self.p[j0];
                let mut delta = f64::INFINITY;
                let mut j1 = 0;
                for j in 1..=m {
                    if !self.used[j] {
                        let cur = cost(i0 - 1, j - 1, &self.cost) - self.u[i0] - self.v[j];
                        if cur < self.minv[j] {
                            self.minv[j] = cur;
                            self.way[j] = j0;
                        }
                        if self.minv[j] < delta {
                            delta = self.minv[j];
                            j1 = j;
                        }
                    }
                }
                if j1 == 0 {
                    // Only possible with non-finite costs: stop rather than loop.
                    break;
                }
                for j in 0..=m {
                    if self.used[j] {
                        self.u[self.p[j]] += delta;
                        self.v[j] -= delta;
                    } else {
                        self.minv[j] -= delta;
                    }
                }
                j0 = j1;
                if self.p[j0] == 0 {
                    break;
                }
            }
            // Flip the augmenting path.
            while j0 != 0 {
                let j1 = self.way[j0];
                self.p[j0] = self.p[j1];
                j0 = j1;
            }
        }
        for j in 1..=m {
            let i = self.p[j];
            if i != 0 {
                if transposed {
                    row_to_col[j - 1] = i - 1;
                } else {
                    row_to_col[i - 1] = j - 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    /// Exhaustive minimum over all injective maps of the smaller side (small sizes only).
    fn brute_force(c: &[Vec<f64>], rows: usize, cols: usize) -> f64 {
        fn go(c: &[Vec<f64>], i: usize, rows: usize, cols: usize, used: &mut Vec<bool>) -> f64 {
            if i == rows {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..cols {
                if !used[j] {
                    used[j] = true;
                    best = best.min(c[i][j] + go(c, i + 1, rows, cols, used));
                    used[j] = false;
                }
            }
            best
        }
        if rows <= cols {
            go(c, 0, rows, cols, &mut vec![false; cols])
        } else {
            let t: Vec<Vec<f64>> = (0..cols)
                .map(|j| (0..rows).map(|i| c[i][j]).collect())
                .collect();
            go(&t, 0, cols, rows, &mut vec![false; rows])
        }
    }

    #[test]
    fn picks_the_cheap_diagonal() {
        let mut h = Hungarian::new();
        let c = [[1.0, 9.0, 9.0], [9.0, 1.0, 9.0], [9.0, 9.0, 1.0]];
        for (i, row) in c.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                h.set(i, j, v);
            }
        }
        let mut a = [UNASSIGNED; MAX_ASSIGN];
        h.solve(3, 3, &mut a);
        assert_eq!(&a[..3], &[0, 1, 2]);
    }

    proptest! {
        #[test]
        fn matches_brute_force(rows in 1usize..6, cols in 1usize..6, seed in prop::collection::vec(0.0f64..10.0, 36)) {
            let c: Vec<Vec<f64>> = (0..rows).map(|i| (0..cols).map(|j| seed[i * 6 + j]).collect()).collect();
            let mut h = Hungarian::new();
            for (i, row) in c.iter().enumerate() { for (j, &v) in row.iter().enumerate() { h.set(i, j, v); } }
            let mut a = [UNASSIGNED; MAX_ASSIGN];
            h.solve(rows, cols, &mut a);
            let mut total = 0.0;
            let mut seen = vec![false; cols];
            let mut assigned = 0;
            for i in 0..rows {
                if a[i] != UNASSIGNED {
                    prop_assert!(!seen[a[i]], "column used twice");
                    seen[a[i]] = true;
                    total += c[i][a[i]];
                    assigned += 1;
                }
            }
            prop_assert_eq!(assigned, rows.min(cols));
            prop_assert!((total - brute_force(&c, rows, cols)).abs() < 1e-9);
        }
    }
}
