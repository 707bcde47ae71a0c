/* The arithmetic of one env step, compiled: actions to rotor thrusts, and the state after the
 * physics to observations, reward terms, info vectors and failure flags.
 *
 * It mirrors the pure-Python path of flexrig_env.envs.formation_v0 (which stays the reference and
 * the fallback; tests check that both agree). Every constant comes from Python through FrConfig:
 * this file holds no physical numbers. It reads and writes MjData's qpos, qvel, ctrl and warning
 * arrays through pointers that Python takes from the bound MjData, and calls no MuJoCo function.
 *
 * Layouts: every offset and size below is a macro (FR_OBS_*, FR_INFO_*, FR_REF_*, FR_STATE_*) that
 * Python passes to the compiler, derived from flexrig_env/envs/layout.py, the one definition.
 */
#include <math.h>

#if !defined(FR_INFO) || !defined(FR_OBS) || !defined(FR_REF_COLS) || !defined(FR_STATE)
#error "compile with the layout macros of flexrig_env.envs.layout.c_defines()"
#endif
/* What the loops below take for granted of the layouts. Two drones (the pair's layouts, every
 * field by name) or a rig of up to 8 (one library per size: the info vector's per-drone blocks
 * by where the first drone's begins, the drones side by side in each). */
#if FR_AGENTS < 2 || FR_AGENTS > 8
#error "the kernel flies 2 to 8 drones"
#endif
#if FR_STATE_QUATERNION != FR_STATE_POSITION + 3 || FR_STATE_ANGULAR_VELOCITY != FR_STATE_VELOCITY + 3
#error "a drone's state: position and quaternion (qpos), velocity and body rates (qvel), each contiguous"
#endif
#if FR_AGENTS == 2
#if FR_INFO_FOLLOWER_EULER != FR_INFO_LEADER_EULER + 3 || FR_INFO_FOLLOWER_REWARD != FR_INFO_LEADER_REWARD + 1
#error "the drones' euler angles and rewards side by side"
#endif
/* A drone's block in the info vector, and its reward terms. */
#define STATE_AT(k) ((k) == 0 ? FR_INFO_LEADER_STATE : FR_INFO_FOLLOWER_STATE)
#define FORMATION_AT(k) ((k) == 0 ? FR_INFO_LEADER_FORMATION : FR_INFO_FOLLOWER_FORMATION)
#define ATTITUDE_AT(k) ((k) == 0 ? FR_INFO_LEADER_ATTITUDE : FR_INFO_FOLLOWER_ATTITUDE)
#define PROXIMITY_AT(k) ((k) == 0 ? FR_INFO_LEADER_PROXIMITY : FR_INFO_FOLLOWER_PROXIMITY)
#endif

#define FR_MAX_WARNINGS 8

typedef struct {
    double *qpos, *qvel, *ctrl;
    const int *warnings;
    long warning_stride; /* in ints */
    int nwarn;
    int warning_index[FR_MAX_WARNINGS];
    int warning_last[FR_MAX_WARNINGS];
    int qadr[FR_AGENTS], vadr[FR_AGENTS], cadr[FR_AGENTS * 4];
    int action_type; /* 0 thrust_torque, 1 rotor_speeds, 2 thrust_rates */
    double actions[FR_AGENTS * 4];
    double W[16], c[4], fmax;
    double omega_max, thrust_coefficient;
    double u_lo, u_hi, inertia[3], rate_gain, max_rate, mixer_inv[16];
    float obs_lo[FR_OBS], obs_hi[FR_OBS];
    double heading, heading_quat[4], lateral[3];
    double vol_lo[3], vol_hi[3];
    double formation_scale, attitude_scale, safe_distance, weights[4];
    float obs[FR_AGENTS * FR_OBS];
    double info[FR_INFO];
    double slots[FR_AGENTS * 3]; /* a rig: each follower's slot per metre of baseline (world), from row 0 */
    double overlaps[FR_AGENTS];  /* a rig: each drone's overlap term */
} FrConfig;

#include <stddef.h>

long fr_config_size(void) { return (long)sizeof(FrConfig); }

/* The byte offset of FrConfig's i-th field (in declaration order), -1 past the last: Python checks
 * its ctypes mirror against every one. */
long fr_config_offset(int i) {
    static const long offsets[] = {
        offsetof(FrConfig, qpos), offsetof(FrConfig, qvel), offsetof(FrConfig, ctrl), offsetof(FrConfig, warnings),
        offsetof(FrConfig, warning_stride), offsetof(FrConfig, nwarn), offsetof(FrConfig, warning_index),
        offsetof(FrConfig, warning_last), offsetof(FrConfig, qadr), offsetof(FrConfig, vadr), offsetof(FrConfig, cadr),
        offsetof(FrConfig, action_type), offsetof(FrConfig, actions), offsetof(FrConfig, W), offsetof(FrConfig, c),
        offsetof(FrConfig, fmax), offsetof(FrConfig, omega_max), offsetof(FrConfig, thrust_coefficient),
        offsetof(FrConfig, u_lo), offsetof(FrConfig, u_hi), offsetof(FrConfig, inertia), offsetof(FrConfig, rate_gain),
        offsetof(FrConfig, max_rate), offsetof(FrConfig, mixer_inv), offsetof(FrConfig, obs_lo),
        offsetof(FrConfig, obs_hi), offsetof(FrConfig, heading), offsetof(FrConfig, heading_quat),
        offsetof(FrConfig, lateral), offsetof(FrConfig, vol_lo), offsetof(FrConfig, vol_hi),
        offsetof(FrConfig, formation_scale), offsetof(FrConfig, attitude_scale), offsetof(FrConfig, safe_distance),
        offsetof(FrConfig, weights), offsetof(FrConfig, obs), offsetof(FrConfig, info), offsetof(FrConfig, slots),
        offsetof(FrConfig, overlaps),
    };
    return i >= 0 && i < (int)(sizeof offsets / sizeof offsets[0]) ? offsets[i] : -1;
}

static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* Validate and clip the staged actions, then write the rotor thrusts of both drones.
 * Returns 1 (and writes nothing) when an action is not finite. thrust_rates reads the body rates
 * now, so it is called before every physics substep. */
int fr_actuate(FrConfig *cf) {
    for (int i = 0; i < FR_AGENTS * 4; i++)
        if (!isfinite(cf->actions[i])) return 1;
    for (int i = 0; i < FR_AGENTS * 4; i++) cf->actions[i] = clamp(cf->actions[i], -1.0, 1.0);
    for (int k = 0; k < FR_AGENTS; k++) {
        const double *a = cf->actions + 4 * k;
        double f[4];
        if (cf->action_type == 0) {
            for (int r = 0; r < 4; r++) {
                double s = cf->W[4 * r] * a[0] + cf->W[4 * r + 1] * a[1] + cf->W[4 * r + 2] * a[2]
                           + cf->W[4 * r + 3] * a[3];
                f[r] = clamp(s + cf->c[r], 0.0, cf->fmax);
            }
        } else if (cf->action_type == 1) {
            for (int r = 0; r < 4; r++) {
                double om = 0.5 * (a[r] + 1.0) * cf->omega_max;
                f[r] = cf->thrust_coefficient * om * om;
            }
        } else {
            const double *w = cf->qvel + cf->vadr[k] + 3;
            const double *I = cf->inertia;
            double iw[3] = {I[0] * w[0], I[1] * w[1], I[2] * w[2]};
            double u[4];
            u[0] = cf->u_lo + 0.5 * (a[0] + 1.0) * (cf->u_hi - cf->u_lo);
            double cross[3] = {w[1] * iw[2] - w[2] * iw[1], w[2] * iw[0] - w[0] * iw[2], w[0] * iw[1] - w[1] * iw[0]};
            for (int j = 0; j < 3; j++)
                u[1 + j] = I[j] * cf->rate_gain * (a[1 + j] * cf->max_rate - w[j]) + cross[j];
            for (int r = 0; r < 4; r++) {
                double s = cf->mixer_inv[4 * r] * u[0] + cf->mixer_inv[4 * r + 1] * u[1]
                           + cf->mixer_inv[4 * r + 2] * u[2] + cf->mixer_inv[4 * r + 3] * u[3];
                f[r] = clamp(s, 0.0, cf->fmax);
            }
        }
        for (int r = 0; r < 4; r++) cf->ctrl[cf->cadr[4 * k + r]] = f[r];
    }
    return 0;
}

/* Remember MuJoCo's warning counters as they are now (after a reset). */
void fr_sync_warnings(FrConfig *cf) {
    for (int i = 0; i < cf->nwarn; i++) cf->warning_last[i] = cf->warnings[cf->warning_stride * cf->warning_index[i]];
}

static void euler(const double *q, double *e) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    e[0] = atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y));
    e[1] = asin(clamp(2 * (w * y - z * x), -1.0, 1.0));
    e[2] = atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z));
}

static double dist3(const double *a, const double *b) {
    double dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
    return sqrt(dx * dx + dy * dy + dz * dz);
}

static double sq(double x) { return x * x; }

/* 1 when a MuJoCo warning counter rose since the last call (counters only grow), else 0. */
static int warning_flags(FrConfig *cf) {
    int flags = 0;
    for (int i = 0; i < cf->nwarn; i++) {
        int n = cf->warnings[cf->warning_stride * cf->warning_index[i]];
        if (n != cf->warning_last[i]) flags |= 1;
        cf->warning_last[i] = n;
    }
    return flags;
}

/* Drone k's state into s (qpos then qvel) and its angles into e; flags: 1 not finite, 2 << k
 * outside the flight volume. */
static int read_state(FrConfig *cf, int k, double *s, double *e) {
    int flags = 0;
    for (int j = 0; j < 7; j++) s[FR_STATE_POSITION + j] = cf->qpos[cf->qadr[k] + j];
    for (int j = 0; j < 6; j++) s[FR_STATE_VELOCITY + j] = cf->qvel[cf->vadr[k] + j];
    for (int j = 0; j < FR_STATE; j++)
        if (!isfinite(s[j])) flags |= 1;
    for (int j = 0; j < 3; j++)
        if (!(cf->vol_lo[j] <= s[FR_STATE_POSITION + j] && s[FR_STATE_POSITION + j] <= cf->vol_hi[j]))
            flags |= 2 << k;
    euler(s + FR_STATE_QUATERNION, e);
    return flags;
}

/* q* (x) qo into r. */
static void conj_mul(const double *q, const double *qo, double *r) {
    double aw = q[0], ax = -q[1], ay = -q[2], az = -q[3];
    r[0] = aw * qo[0] - ax * qo[1] - ay * qo[2] - az * qo[3];
    r[1] = aw * qo[1] + ax * qo[0] + ay * qo[3] - az * qo[2];
    r[2] = aw * qo[2] - ax * qo[3] + ay * qo[0] + az * qo[1];
    r[3] = aw * qo[3] + ax * qo[2] - ay * qo[1] + az * qo[0];
}

/* One drone's observation row, clipped into the bounds, as float32 into out. */
static void store_row(FrConfig *cf, const double *row, float *out) {
    for (int j = 0; j < FR_OBS; j++) {
        float v = (float)row[j];
        out[j] = v < cf->obs_lo[j] ? cf->obs_lo[j] : (v > cf->obs_hi[j] ? cf->obs_hi[j] : v);
    }
}

#if FR_AGENTS == 2
/* Observations, reward terms and infos of both drones from the state now and ``ref``, this step's
 * reference row. Returns failure flags: 1 diverged (a MuJoCo warning counter rose or the state is
 * not finite), 2 the leader and 4 the follower outside the flight volume. */
int fr_observe(FrConfig *cf, const double *ref, double overlap) {
    double *inf = cf->info;
    int flags = warning_flags(cf);
    for (int k = 0; k < FR_AGENTS; k++) {
        flags |= read_state(cf, k, inf + STATE_AT(k), inf + FR_INFO_LEADER_EULER + 3 * k);
    }
    const double *lead = inf + FR_INFO_LEADER_STATE, *fol = inf + FR_INFO_FOLLOWER_STATE;
    const double *lp = lead + FR_STATE_POSITION, *lq = lead + FR_STATE_QUATERNION, *lv = lead + FR_STATE_VELOCITY;
    const double *fp = fol + FR_STATE_POSITION, *fq = fol + FR_STATE_QUATERNION;
    const double *path = ref + FR_REF_PATH_POSITION, *path_vel = ref + FR_REF_PATH_VELOCITY;
    const double *path_acc = ref + FR_REF_PATH_ACCELERATION, *dys = ref + FR_REF_BASELINE;
    double leader_yaw = inf[FR_INFO_LEADER_EULER + 2];
    double ref_l[FR_HORIZONS * 3], ref_f[FR_HORIZONS * 3];
    for (int h = 0; h < FR_HORIZONS; h++)
        for (int j = 0; j < 3; j++) {
            ref_l[3 * h + j] = path[3 * h + j];
            ref_f[3 * h + j] = lp[j] + path[3 * h + j] - path[j] + dys[h] * cf->lateral[j];
        }
    for (int j = 0; j < 3; j++) {
        inf[FR_INFO_LEADER_REFERENCE_POSITION + j] = ref_l[j];
        inf[FR_INFO_PATH_VELOCITY + j] = path_vel[j];
        inf[FR_INFO_FOLLOWER_REFERENCE_POSITION + j] = ref_f[j];
        inf[FR_INFO_LEADER_VELOCITY + j] = lv[j];
        inf[FR_INFO_PATH_ACCELERATION + j] = path_acc[j];
    }

    for (int k = 0; k < FR_AGENTS; k++) {
        const double *s = inf + STATE_AT(k), *o = inf + STATE_AT(1 - k);
        const double *q = s + FR_STATE_QUATERNION, *qo = o + FR_STATE_QUATERNION;
        const double *rf = k == 0 ? ref_l : ref_f;
        const double *rvel = k == 0 ? path_vel : lv;
        double ryaw = k == 0 ? cf->heading : leader_yaw;
        double row[FR_OBS];
        for (int j = 0; j < 3; j++) {
            row[FR_OBS_POSITION + j] = s[FR_STATE_POSITION + j];
            row[FR_OBS_VELOCITY + j] = s[FR_STATE_VELOCITY + j];
            row[FR_OBS_ANGULAR_VELOCITY + j] = s[FR_STATE_ANGULAR_VELOCITY + j];
            row[FR_OBS_PARTNER_RELATIVE_POSITION + j] = o[FR_STATE_POSITION + j] - s[FR_STATE_POSITION + j];
            row[FR_OBS_REFERENCE_VELOCITY + j] = rvel[j];
        }
        for (int j = 0; j < 4; j++) row[FR_OBS_QUATERNION + j] = q[j];
        conj_mul(q, qo, row + FR_OBS_PARTNER_RELATIVE_QUATERNION);
        for (int h = 0; h < FR_HORIZONS; h++)
            for (int j = 0; j < 3; j++)
                row[FR_OBS_REFERENCE_RELATIVE_POSITION + 3 * h + j] = rf[3 * h + j] - s[FR_STATE_POSITION + j];
        row[FR_OBS_REFERENCE_YAW] = cos(ryaw);
        row[FR_OBS_REFERENCE_YAW + 1] = sin(ryaw);
        store_row(cf, row, cf->obs + FR_OBS * k);
    }

    const double *hq = cf->heading_quat;
    double cos_half[2] = {fabs(lq[0] * hq[0] + lq[1] * hq[1] + lq[2] * hq[2] + lq[3] * hq[3]),
                          fabs(fq[0] * lq[0] + fq[1] * lq[1] + fq[2] * lq[2] + fq[3] * lq[3])};
    double errors[2] = {dist3(lp, ref_l), dist3(fp, ref_f)};
    double distance = dist3(lp, fp);
    double proximity = cf->safe_distance > 0 ? fmax(0.0, 1.0 - distance / cf->safe_distance) : 0.0;
    for (int k = 0; k < FR_AGENTS; k++) {
        double formation = exp(-sq(errors[k] / cf->formation_scale));
        double attitude = exp(-sq(2.0 * acos(fmin(1.0, cos_half[k])) / cf->attitude_scale));
        inf[FORMATION_AT(k)] = formation;
        inf[ATTITUDE_AT(k)] = attitude;
        inf[PROXIMITY_AT(k)] = -proximity;
        inf[FR_INFO_LEADER_REWARD + k] = cf->weights[0] * formation + cf->weights[1] * attitude
                                         + cf->weights[2] * overlap + cf->weights[3] * -proximity;
    }
    inf[FR_INFO_DISTANCE] = distance;
    inf[FR_INFO_LEADER_YAW] = leader_yaw;
    inf[FR_INFO_BASELINE] = dys[0];
    return flags;
}
#else
/* A rig of FR_AGENTS drones (flexrig_env.envs.rig_step in Python): every follower's reference is its
 * slot, every drone observes the leader's relative pose and its nearest neighbour's, and its safety
 * term reads that neighbour's distance; each drone's overlap term is in cf->overlaps. Flags as the
 * pair's, 2 << k for drone k outside the flight volume. */
int fr_observe(FrConfig *cf, const double *ref, double overlap) {
    (void)overlap;
    double *inf = cf->info;
    int flags = warning_flags(cf);
    const double *st[FR_AGENTS];
    for (int k = 0; k < FR_AGENTS; k++) {
        flags |= read_state(cf, k, inf + FR_INFO_STATES + FR_STATE * k, inf + FR_INFO_EULERS + 3 * k);
        st[k] = inf + FR_INFO_STATES + FR_STATE * k;
    }
    const double *lp = st[0] + FR_STATE_POSITION, *lq = st[0] + FR_STATE_QUATERNION, *lv = st[0] + FR_STATE_VELOCITY;
    const double *path = ref + FR_REF_PATH_POSITION, *path_vel = ref + FR_REF_PATH_VELOCITY;
    const double *path_acc = ref + FR_REF_PATH_ACCELERATION, *dys = ref + FR_REF_BASELINE;
    double leader_yaw = inf[FR_INFO_EULERS + 2];
    double refs[FR_HORIZONS][FR_AGENTS][3];
    for (int h = 0; h < FR_HORIZONS; h++)
        for (int j = 0; j < 3; j++) {
            refs[h][0][j] = path[3 * h + j];
            for (int k = 1; k < FR_AGENTS; k++)
                refs[h][k][j] = (lp[j] + (path[3 * h + j] - path[j])) + dys[h] * cf->slots[3 * (k - 1) + j];
        }
    for (int j = 0; j < 3; j++) {
        inf[FR_INFO_LEADER_REFERENCE_POSITION + j] = refs[0][0][j];
        inf[FR_INFO_PATH_VELOCITY + j] = path_vel[j];
        for (int k = 1; k < FR_AGENTS; k++) inf[FR_INFO_REFERENCES + 3 * (k - 1) + j] = refs[0][k][j];
        inf[FR_INFO_LEADER_VELOCITY + j] = lv[j];
        inf[FR_INFO_PATH_ACCELERATION + j] = path_acc[j];
    }
    int nearest[FR_AGENTS];
    double gap[FR_AGENTS];
    for (int k = 0; k < FR_AGENTS; k++) { /* the first of equally near drones, as NumPy's argmin */
        gap[k] = INFINITY;
        nearest[k] = k == 0 ? 1 : 0;
        for (int j = 0; j < FR_AGENTS; j++) {
            if (j == k) continue;
            double d = dist3(st[k] + FR_STATE_POSITION, st[j] + FR_STATE_POSITION);
            if (d < gap[k]) gap[k] = d, nearest[k] = j;
        }
    }
    const double *hq = cf->heading_quat;
    for (int k = 0; k < FR_AGENTS; k++) {
        const double *s = st[k], *p = s + FR_STATE_POSITION, *q = s + FR_STATE_QUATERNION;
        const double *o = st[nearest[k]];
        double row[FR_OBS];
        for (int j = 0; j < 3; j++) {
            row[FR_OBS_POSITION + j] = p[j];
            row[FR_OBS_VELOCITY + j] = s[FR_STATE_VELOCITY + j];
            row[FR_OBS_ANGULAR_VELOCITY + j] = s[FR_STATE_ANGULAR_VELOCITY + j];
            row[FR_OBS_LEADER_RELATIVE_POSITION + j] = lp[j] - p[j];
            row[FR_OBS_NEIGHBOUR_RELATIVE_POSITION + j] = o[FR_STATE_POSITION + j] - p[j];
            row[FR_OBS_REFERENCE_VELOCITY + j] = k == 0 ? path_vel[j] : lv[j];
        }
        for (int j = 0; j < 4; j++) row[FR_OBS_QUATERNION + j] = q[j];
        if (k == 0) {
            double *r = row + FR_OBS_LEADER_RELATIVE_QUATERNION;
            r[0] = 1.0, r[1] = r[2] = r[3] = 0.0;
        } else {
            conj_mul(q, lq, row + FR_OBS_LEADER_RELATIVE_QUATERNION);
        }
        conj_mul(q, o + FR_STATE_QUATERNION, row + FR_OBS_NEIGHBOUR_RELATIVE_QUATERNION);
        for (int h = 0; h < FR_HORIZONS; h++)
            for (int j = 0; j < 3; j++) row[FR_OBS_REFERENCE_RELATIVE_POSITION + 3 * h + j] = refs[h][k][j] - p[j];
        double ryaw = k == 0 ? cf->heading : leader_yaw;
        row[FR_OBS_REFERENCE_YAW] = cos(ryaw);
        row[FR_OBS_REFERENCE_YAW + 1] = sin(ryaw);
        store_row(cf, row, cf->obs + FR_OBS * k);

        const double *rq = k == 0 ? hq : lq;
        double cos_half = fabs(q[0] * rq[0] + q[1] * rq[1] + q[2] * rq[2] + q[3] * rq[3]);
        double formation = exp(-sq(dist3(p, refs[0][k]) / cf->formation_scale));
        double attitude = exp(-sq(2.0 * acos(fmin(1.0, cos_half)) / cf->attitude_scale));
        double proximity = cf->safe_distance > 0 ? fmax(0.0, 1.0 - gap[k] / cf->safe_distance) : 0.0;
        inf[FR_INFO_TERMS + 3 * k] = formation;
        inf[FR_INFO_TERMS + 3 * k + 1] = attitude;
        inf[FR_INFO_TERMS + 3 * k + 2] = -proximity;
        inf[FR_INFO_REWARDS + k] = cf->weights[0] * formation + cf->weights[1] * attitude
                                   + cf->weights[2] * cf->overlaps[k] + cf->weights[3] * -proximity;
        if (k > 0) {
            inf[FR_INFO_DISTANCES + k - 1] = dist3(p, lp);
            double slot[3] = {dys[0] * cf->slots[3 * (k - 1)], dys[0] * cf->slots[3 * (k - 1) + 1],
                              dys[0] * cf->slots[3 * (k - 1) + 2]};
            inf[FR_INFO_SLOTS + k - 1] = sqrt(slot[0] * slot[0] + slot[1] * slot[1] + slot[2] * slot[2]);
        }
    }
    inf[FR_INFO_LEADER_YAW] = leader_yaw;
    return flags;
}
#endif

/* -- the geometric overlap's arithmetic (flexrig_env.perception.overlap in Python) ---------------
 * Camera rotations come from MuJoCo's cam_xmat (x right, y up, z back); OpenCV axes are x right,
 * y down, z forward: R = xmat diag(1, -1, -1). */

/* World directions (n, 3) of the rays of a camera's grid, given in its OpenCV frame. */
void fr_overlap_rays(const double *xmat, const double *dirs_cam, int n, double *dirs) {
    for (int k = 0; k < n; k++) {
        const double *d = dirs_cam + 3 * k;
        for (int i = 0; i < 3; i++)
            dirs[3 * k + i] = xmat[3 * i] * d[0] - xmat[3 * i + 1] * d[1] - xmat[3 * i + 2] * d[2];
    }
}

/* From camera A's ray hits (geomid < 0: no hit), the hit points that lie inside camera B's image
 * and in front of it: unit directions from B (dirs_b) and distances (ranges), packed. Returns
 * their number; *nhit is the number of A's rays that hit. */
int fr_overlap_targets(const double *pos_a, const double *dirs_a, const int *geomid, const double *dist, int n,
                       const double *pos_b, const double *xmat_b, const double *half_tan, double *dirs_b,
                       double *ranges, int *nhit) {
    int hits = 0, m = 0;
    for (int k = 0; k < n; k++) {
        if (geomid[k] < 0) continue;
        hits++;
        double delta[3], pc[3];
        for (int i = 0; i < 3; i++) delta[i] = pos_a[i] + dirs_a[3 * k + i] * dist[k] - pos_b[i];
        /* pc = R_b^T delta */
        pc[0] = xmat_b[0] * delta[0] + xmat_b[3] * delta[1] + xmat_b[6] * delta[2];
        pc[1] = -(xmat_b[1] * delta[0] + xmat_b[4] * delta[1] + xmat_b[7] * delta[2]);
        pc[2] = -(xmat_b[2] * delta[0] + xmat_b[5] * delta[1] + xmat_b[8] * delta[2]);
        if (!(fabs(pc[0]) < pc[2] * half_tan[0] && fabs(pc[1]) < pc[2] * half_tan[1])) continue;
        double r = sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2]);
        for (int i = 0; i < 3; i++) dirs_b[3 * m + i] = delta[i] / r;
        ranges[m++] = r;
    }
    *nhit = hits;
    return m;
}

/* How many of B's rays reach their target: nothing hit, or a hit no nearer than range - tolerance. */
int fr_overlap_count(const int *geomid, const double *dist, const double *ranges, int m, double tolerance) {
    int seen = 0;
    for (int k = 0; k < m; k++)
        if (geomid[k] < 0 || dist[k] >= ranges[k] - tolerance) seen++;
    return seen;
}
