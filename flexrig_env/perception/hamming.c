/* Nearest neighbours of binary descriptors (ORB's 256 bits) in Hamming space, brute force.
 *
 * The same result as OpenCV's BFMatcher(NORM_HAMMING).knnMatch(k=2) for the ratio test (ties
 * included: a tie for the nearest makes the second distance equal to the first, which the test
 * rejects either way), about four times faster on this project's machines: the hardware popcount
 * on 64-bit words where OpenCV's generic build counts bytes through a table. */
#include <stdint.h>
#include <string.h>

#define WORDS 4 /* 32-byte descriptors */

/* For each of the na descriptors of a: the index of its nearest in b (nb of them), the distance to
 * it and the distance to the second nearest (nb >= 2). */
void fr_hamming_knn2(const uint8_t *a, int na, const uint8_t *b, int nb, int *nearest, int *d_first,
                     int *d_second) {
    for (int i = 0; i < na; i++) {
        uint64_t q[WORDS];
        memcpy(q, a + 32 * (long)i, sizeof q);
        int best = 1 << 30, second = 1 << 30, index = -1;
        const uint8_t *row = b;
        for (int j = 0; j < nb; j++, row += 32) {
            uint64_t w[WORDS];
            memcpy(w, row, sizeof w);
            int d = __builtin_popcountll(q[0] ^ w[0]) + __builtin_popcountll(q[1] ^ w[1])
                    + __builtin_popcountll(q[2] ^ w[2]) + __builtin_popcountll(q[3] ^ w[3]);
            if (d < second) {
                if (d < best) {
                    second = best;
                    best = d;
                    index = j;
                } else {
                    second = d;
                }
            }
        }
        nearest[i] = index;
        d_first[i] = best;
        d_second[i] = second;
    }
}
