/* Block-matched disparities refined with a slope along the columns (perception/slant.py).
 *
 * For each pixel (u, v) of the rectified left image and its disparity d, Gauss-Newton on the
 * zero-mean window of the left image against the zero-mean window of the right image sampled at
 * x = u + du - (d + s dv) on the same rows, over d and the slope s (the Jacobian of a zero-mean
 * window is the gradient less its window mean). The same arithmetic as slant.py's NumPy
 * reference (which the tests hold it to), in a loop per pixel instead of arrays of every window.
 * A fit that leaves the bounds of a match (MAX_MOVE plus half a window of disparity, a slope of
 * half a window per row) has failed: it is not followed further, so no sample leaves the image's
 * reach by more than those bounds. */
#include <math.h>

/* row[x0 + i], i = 0 .. n - 1, linearly interpolated, the border replicated: the columns of a
 * window's row are whole pixels apart, so one fraction serves the row. */
static void sample_row(const float *row, int w, double x0, int n, double *out) {
    double f = floor(x0), t = x0 - f;
    long i = (long)f;
    if (i >= 0 && i + n < w) { /* inside the row: no clamping (the loop vectorises) */
        const float *p = row + i;
        for (int k = 0; k < n; k++) out[k] = (1.0 - t) * p[k] + t * p[k + 1];
        return;
    }
    for (int k = 0; k < n; k++, i++) {
        long i0 = i < 0 ? 0 : (i > w - 1 ? w - 1 : i);
        long i1 = i + 1 < 0 ? 0 : (i + 1 > w - 1 ? w - 1 : i + 1);
        out[k] = (1.0 - t) * row[i0] + t * row[i1];
    }
}

/* out[k]: the refined disparity of pixel k (its own where not refined), refined[k]: 1 where it is. */
void fr_refine_slanted(const float *left, const float *right, const float *gradient, int w, int h,
                       const int *us, const int *vs, const double *disparity, int n, int half, int iterations,
                       double min_slope, double max_move, double cost_ratio, double *out, unsigned char *refined) {
    int side = 2 * half + 1, size = side * side;
    double window[size];
    const float *rows_r[side], *rows_g[side];
    for (int k = 0; k < n; k++) {
        int u = us[k], v = vs[k];
        double mean = 0.0;
        for (int j = 0; j < side; j++) {
            int y = v - half + j;
            y = y < 0 ? 0 : (y > h - 1 ? h - 1 : y);
            rows_r[j] = right + (long)y * w;
            rows_g[j] = gradient + (long)y * w;
            for (int i = 0; i < side; i++) {
                int x = u - half + i;
                x = x < 0 ? 0 : (x > w - 1 ? w - 1 : x);
                window[j * side + i] = left[(long)y * w + x];
                mean += window[j * side + i];
            }
        }
        mean /= size;
        for (int m = 0; m < size; m++) window[m] -= mean;
        double d = disparity[k], s = 0.0, start = 0.0, cost = 0.0;
        int failed = 0;
        for (int step = 0; step <= iterations; step++) {
            double r[size], g[size], mean_r = 0.0;
            for (int j = 0; j < side; j++) {
                double x0 = (double)(u - half) - (d + s * (j - half));
                sample_row(rows_r[j], w, x0, side, r + j * side);
                if (step < iterations) sample_row(rows_g[j], w, x0, side, g + j * side);
            }
            for (int m = 0; m < size; m++) mean_r += r[m];
            mean_r /= size;
            cost = 0.0;
            for (int m = 0; m < size; m++) {
                r[m] -= mean_r + window[m];
                cost += r[m] * r[m];
            }
            if (step == 0) start = cost;
            if (step == iterations) break;
            double mean_g = 0.0, mean_gv = 0.0;
            for (int j = 0; j < side; j++)
                for (int i = 0; i < side; i++) {
                    mean_g += g[j * side + i];
                    mean_gv += g[j * side + i] * (j - half);
                }
            mean_g /= size;
            mean_gv /= size;
            double h00 = 0.0, h01 = 0.0, h11 = 0.0, b0 = 0.0, b1 = 0.0;
            for (int j = 0; j < side; j++) {
                double dv = j - half;
                for (int i = 0; i < side; i++) {
                    double gj = g[j * side + i], a = gj - mean_g, c = gj * dv - mean_gv, rj = r[j * side + i];
                    h00 += a * a;
                    h01 += a * c;
                    h11 += c * c;
                    b0 += gj * rj; /* the residual sums to zero: the means drop out of these */
                    b1 += gj * dv * rj;
                }
            }
            double det = h00 * h11 - h01 * h01;
            d += (h11 * b0 - h01 * b1) / det;
            s += (h00 * b1 - h01 * b0) / det;
            if (!(fabs(d - disparity[k]) <= max_move + half) || !(fabs(s) <= half)) { /* NaN included */
                failed = 1;
                break;
            }
        }
        int ok = !failed && fabs(d - disparity[k]) < max_move && fabs(s) > min_slope && cost < cost_ratio * start;
        out[k] = ok ? d : disparity[k];
        refined[k] = (unsigned char)ok;
    }
}
