/* The per-control-step sensing, observation and reward of env.py (env.sense, env.observe,
 * env.observe_general and reward.reward_terms), in C.
 *
 * env.py keeps the definition in numpy and is the reference: tests/test_kernel.py checks
 * that both give the same numbers (to 1e-12; the order of floating-point sums may differ).
 * This exists for speed only: a control step calls numpy some 40 times, and each call costs
 * microseconds with the caches cold after 10 physics steps, which made a served grasp 1.4x
 * its bare physics (docs/RELIABILITY.md "Performance").
 *
 * The functions: sense(plan_address, t, first); advance(plan_address, t, reward), which is
 * env.step's physics and checks followed by sense and, when asked, the reward;
 * advance_batch, advance for a trainer shard's episodes in one call; net_act, the policy
 * network of net.PolicyNet; run, the closed loop of the network and advance; and two for the
 * environment's set-up and the benchmark, kinematics_tips and replay. sense, advance,
 * advance_batch and run write the control step's row of the episode's record when the plan
 * has one (rollout.EpisodeRecorder.begin). `plan` is an int64 array that env.Kernel
 * fills once per episode (its layout is the P_* indices below, mirrored in env.py): the
 * addresses of the mjModel, the mjData and the output buffers, and the scene's indices.
 * Frames and units are env.py's: hand (palm) frame, metres, radians, seconds.
 *
 * MuJoCo's fatal errors (mju_error, e.g. its stack arena exhausted) end in the active log
 * handler, which must not return. Called through the Python bindings they become
 * mujoco.FatalError; called from here, MuJoCo's default handler would exit the process. So
 * this module installs a log handler at import that, on a thread inside a guarded physics
 * loop (guarded_steps), keeps the message and longjmps back out of mj_step; every other
 * message goes on to the handler it replaced. advance() then returns 3 and fatal_message()
 * says why; env.py raises SimulationFailed, as its numpy path does for mujoco.FatalError.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <setjmp.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include <mujoco/mujoco.h>

#define N_TIPS 5
#define N_JOINTS 15
#define N_DOFS 20

/* plan layout (int64 entries) */
enum {
  P_MODEL = 0, P_DATA, P_OUT, P_OBS, P_PREV, P_PAIR_TIP, P_PAIR_HAND, P_TIP_MASS, P_REALS,
  P_N_STEPS, P_PALM, P_OBJECT_BODY, P_OBJECT_GEOM, P_STRIDE,
  P_OFF_PHASE, P_OFF_SCALE, P_OFF_TIPSUM, P_OFF_CENTROID, P_OFF_JOINT_POS, P_OFF_JOINT_VEL,
  P_OFF_TIP_TO_SURFACE, P_OBS_SIZE,
  P_ACTION, P_WRIST, P_FINGER_ACT_START, P_WRIST_ACT_START, P_SUBSTEPS, P_OBJECT_NGEOM,
  /* the general layout (0: the paper layout): its per-episode reals (G_* below) */
  P_GENERAL, P_PALM_GEOM, P_OFF_EXTENTS, P_OFF_AXES, P_OFF_UP, P_OFF_APPROACH, P_OFF_PALM_SURFACE,
  /* the reward (0: none): its reals (W_* below), the reference per control step (dof and
   * velocity [n + 1, 20], fingertips [n + 1, 5, 3]), the terms out (T_* below), the hold
   * term's state (the object minus the palm at lift start, then 1 once set), the lift's step */
  P_REWARD, P_REF_DOF, P_REF_VEL, P_REF_TIPS, P_TERMS, P_DRIFT, P_LIFT_STEP,
  /* the episode's record (0: none): one row of K_SIZE doubles per control step 0..n (K_*
   * below), and the observations [n + 1, P_RECORD_OBS_SIZE] (0: not kept) */
  P_RECORD, P_RECORD_OBS, P_RECORD_OBS_SIZE,
  P_TIP_GEOM,                              /* 5 */
  P_JOINT_BODY = P_TIP_GEOM + N_TIPS,      /* 15 */
  P_DOF_QPOS = P_JOINT_BODY + N_JOINTS,    /* 20 */
  P_DOF_QVEL = P_DOF_QPOS + N_DOFS,        /* 20 */
  P_ANGLE_IDX = P_DOF_QVEL + N_DOFS,       /* 20 */
  P_RATE_IDX = P_ANGLE_IDX + N_DOFS,       /* 20 */
  P_JOINT_START = P_RATE_IDX + N_DOFS,     /* 15: each joint's first DoF */
  P_SIZE = P_JOINT_START + N_JOINTS
};

/* general reals: the object's principal extents (m), the approach direction (unit, world) */
enum { G_EXTENTS = 0, G_APPROACH = 3, G_SIZE = 6 };

/* reward reals (reward.RewardWeights, the episode's RewardSetting, the normalisers) */
enum {
  W_P = 0, W_V, W_E, W_RHO, W_C, W_A, W_PHI_TRANS, W_HANG_PHASE, W_HANG_PENALTY, W_DRIFT_CAP,
  W_PEN_FREE, W_PEN_SPAN, W_IMITATION, W_ADAPTIVE, W_RAMP, W_HOLD, W_PEN, W_MAX_POSE_DEV,
  W_MAX_VEL_DEV, W_POSE_TOLERANCE, W_OBJECT_SIZE, W_FINGER_LENGTH_SUM, W_SIZE
};

/* reward terms out, in reward.TERM_NAMES' order */
enum {
  T_P = 0, T_V, T_E, T_RHO, T_C, T_A, T_IMITATION, T_ADAPTIVE, T_W_IMITATION, T_W_ADAPTIVE,
  T_H, T_W_HOLD, T_PEN, T_W_PEN, T_TOTAL, T_SIZE
};

/* out layout (doubles): what env.Sensed holds */
enum {
  O_JOINT_POS = 0,                     /* 15 x 3 */
  O_TIPS = O_JOINT_POS + 3 * N_JOINTS, /* 5 x 3 */
  O_TIP_VEC = O_TIPS + 3 * N_TIPS,     /* 5 x 3 */
  O_TIP_DIST = O_TIP_VEC + 3 * N_TIPS, /* 5 */
  O_TOUCHING = O_TIP_DIST + N_TIPS,    /* 5, 0 or 1 */
  O_CENTROID = O_TOUCHING + N_TIPS,    /* 1 */
  O_PENETRATION,                       /* 1 */
  O_SIZE
};

/* record row layout (doubles): what rollout.EpisodeRecorder keeps of a control step, world
 * frame; the terms only after a step with the reward */
enum {
  K_DOF = 0,                   /* 20, rad */
  K_PALM = K_DOF + N_DOFS,     /* 3, m */
  K_OBJECT_POS = K_PALM + 3,   /* 3, m */
  K_OBJECT_QUAT = K_OBJECT_POS + 3, /* 4 (w, x, y, z) */
  K_TOUCHING = K_OBJECT_QUAT + 4,   /* 5, 0 or 1 */
  K_CENTROID = K_TOUCHING + N_TIPS, /* 1, m */
  K_PENETRATION,                    /* 1, m */
  K_TERMS,                          /* T_SIZE */
  K_SIZE = K_TERMS + T_SIZE
};

/* reals layout (doubles): tip_mass_sum, scale, joint-velocity interval (s), the action
 * bound (rad/s), the joint-speed bound of the divergence check (rad/s), the search radius
 * of the fingertip distances (m) */
enum { R_TIP_MASS_SUM = 0, R_SCALE, R_DT, R_MAX_DOF_SPEED, R_MAX_QVEL, R_DISTMAX };

/* out = (x - origin) expressed in the frame whose rotation (row-major, world from frame) is
 * rot: out_j = sum_i (x_i - origin_i) rot[3 i + j], as numpy's (x - origin) @ rot. */
static inline void to_frame(const mjtNum* x, const mjtNum* origin, const mjtNum* rot, double* out) {
  double v0 = x[0] - origin[0], v1 = x[1] - origin[1], v2 = x[2] - origin[2];
  for (int j = 0; j < 3; j++) out[j] = v0 * rot[j] + v1 * rot[3 + j] + v2 * rot[6 + j];
}

static void sense_observe(const int64_t* p, long t, int first) {
  const mjModel* m = (const mjModel*)(intptr_t)p[P_MODEL];
  mjData* d = (mjData*)(intptr_t)p[P_DATA];
  double* out = (double*)(intptr_t)p[P_OUT];
  double* obs = (double*)(intptr_t)p[P_OBS];
  double* prev = (double*)(intptr_t)p[P_PREV];
  const int64_t* pair_tip = (const int64_t*)(intptr_t)p[P_PAIR_TIP];
  const uint8_t* pair_hand = (const uint8_t*)(intptr_t)p[P_PAIR_HAND];
  const double* tip_mass = (const double*)(intptr_t)p[P_TIP_MASS];
  const double* reals = (const double*)(intptr_t)p[P_REALS];
  const int palm = (int)p[P_PALM], obj_body = (int)p[P_OBJECT_BODY], og = (int)p[P_OBJECT_GEOM];
  const int ong = (int)p[P_OBJECT_NGEOM];
  const int64_t stride = p[P_STRIDE];

  /* fingertip-to-object distances and the nearest points, as env.sense: the nearest of the
   * object's geoms (one, or a mesh's hulls, contiguous from og) */
  mjtNum fromto[6 * N_TIPS];
  double* dist = out + O_TIP_DIST;
  for (int i = 0; i < N_TIPS; i++) {
    dist[i] = mj_geomDistance(m, d, (int)p[P_TIP_GEOM + i], og, reals[R_DISTMAX], fromto + 6 * i);
    for (int h = og + 1; h < og + ong; h++) {
      mjtNum other[6];
      mjtNum dh = mj_geomDistance(m, d, (int)p[P_TIP_GEOM + i], h, reals[R_DISTMAX], other);
      if (dh < dist[i]) {
        dist[i] = dh;
        memcpy(fromto + 6 * i, other, sizeof(other));
      }
    }
  }
  const mjtNum* rot = d->xmat + 9 * palm;
  const mjtNum* origin = d->xpos + 3 * palm;
  for (int k = 0; k < N_JOINTS; k++) {
    to_frame(d->xpos + 3 * p[P_JOINT_BODY + k], origin, rot, out + O_JOINT_POS + 3 * k);
  }
  double centroid[3] = {0.0, 0.0, 0.0};
  for (int i = 0; i < N_TIPS; i++) {
    const mjtNum* tw = d->geom_xpos + 3 * p[P_TIP_GEOM + i];
    to_frame(tw, origin, rot, out + O_TIPS + 3 * i);
    for (int j = 0; j < 3; j++) centroid[j] += tip_mass[i] * tw[j];
    mjtNum vec[3] = {fromto[6 * i + 3] - fromto[6 * i], fromto[6 * i + 4] - fromto[6 * i + 1],
                     fromto[6 * i + 5] - fromto[6 * i + 2]};
    const mjtNum zero[3] = {0.0, 0.0, 0.0};
    to_frame(vec, zero, rot, out + O_TIP_VEC + 3 * i);
  }

  /* contacts: which fingertips touch the object, the deepest hand-object contact */
  double* touching = out + O_TOUCHING;
  for (int i = 0; i < N_TIPS; i++) touching[i] = 0.0;
  double deepest = 0.0;
  for (int c = 0; c < d->ncon; c++) {
    const mjContact* con = d->contact + c;
    int64_t idx = (int64_t)con->geom[0] * stride + con->geom[1];
    int64_t tip = pair_tip[idx];
    if (tip >= 0) touching[tip] = 1.0;
    if (pair_hand[idx] && -con->dist > deepest) deepest = -con->dist;
  }
  out[O_PENETRATION] = deepest;

  /* eq. 14 centroid to the object's centre */
  const mjtNum* oc = d->xpos + 3 * obj_body;
  double dc0 = centroid[0] / reals[R_TIP_MASS_SUM] - oc[0];
  double dc1 = centroid[1] / reals[R_TIP_MASS_SUM] - oc[1];
  double dc2 = centroid[2] / reals[R_TIP_MASS_SUM] - oc[2];
  out[O_CENTROID] = sqrt(dc0 * dc0 + dc1 * dc1 + dc2 * dc2);

  /* the observation, laid out as observation.FIELDS (env.observe) */
  memset(obs, 0, sizeof(double) * (size_t)p[P_OBS_SIZE]);
  obs[p[P_OFF_PHASE]] = (double)t / (double)p[P_N_STEPS];
  obs[p[P_OFF_SCALE]] = reals[R_SCALE];
  double tipsum = 0.0;
  for (int i = 0; i < N_TIPS; i++) tipsum += dist[i] > 0.0 ? dist[i] : 0.0;
  obs[p[P_OFF_TIPSUM]] = tipsum;
  obs[p[P_OFF_CENTROID]] = out[O_CENTROID];
  const double* local = out + O_JOINT_POS;
  double* jp = obs + p[P_OFF_JOINT_POS];
  double* jv = obs + p[P_OFF_JOINT_VEL];
  for (int k = 0; k < 3 * N_JOINTS; k++) {
    jp[k] = local[k];
    jv[k] = first ? 0.0 : (local[k] - prev[k]) / reals[R_DT];
    prev[k] = local[k];
  }
  for (int i = 0; i < N_DOFS; i++) {
    obs[p[P_ANGLE_IDX + i]] = d->qpos[p[P_DOF_QPOS + i]];
    obs[p[P_RATE_IDX + i]] = d->qvel[p[P_DOF_QVEL + i]];
  }
  memcpy(obs + p[P_OFF_TIP_TO_SURFACE], out + O_TIP_VEC, sizeof(double) * 3 * N_TIPS);

  /* the general layout's fields (env.observe_general), hand frame */
  const double* g = (const double*)(intptr_t)p[P_GENERAL];
  if (g == NULL) return;
  memcpy(obs + p[P_OFF_EXTENTS], g + G_EXTENTS, sizeof(double) * 3);
  const mjtNum* axes = d->ximat + 9 * obj_body; /* its columns: the principal axes, world */
  double* ax = obs + p[P_OFF_AXES];
  for (int i = 0; i < 3; i++) {
    for (int j = 0; j < 3; j++) {
      ax[3 * i + j] = axes[i] * rot[j] + axes[3 + i] * rot[3 + j] + axes[6 + i] * rot[6 + j];
    }
  }
  memcpy(obs + p[P_OFF_UP], rot + 6, sizeof(double) * 3);
  const mjtNum zero[3] = {0.0, 0.0, 0.0};
  to_frame(g + G_APPROACH, zero, rot, obs + p[P_OFF_APPROACH]);
  mjtNum nearest = INFINITY, best[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
  for (int h = og; h < og + ong; h++) {
    mjtNum other[6];
    mjtNum dh = mj_geomDistance(m, d, (int)p[P_PALM_GEOM], h, reals[R_DISTMAX], other);
    if (dh < nearest) {
      nearest = dh;
      memcpy(best, other, sizeof(best));
    }
  }
  mjtNum vec[3] = {best[3] - best[0], best[4] - best[1], best[5] - best[2]};
  to_frame(vec, zero, rot, obs + p[P_OFF_PALM_SURFACE]);
}

static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* sum over the 15 joints of the norm of each joint's DoFs of a - b (reward._per_joint_norm) */
static double per_joint_norm(const double* a, const double* b, const int64_t* start) {
  double total = 0.0;
  for (int j = 0; j < N_JOINTS; j++) {
    int64_t end = j + 1 < N_JOINTS ? start[j + 1] : N_DOFS;
    double sq = 0.0;
    for (int64_t i = start[j]; i < end; i++) sq += (a[i] - b[i]) * (a[i] - b[i]);
    total += sqrt(sq);
  }
  return total;
}

/* reward.reward_terms of control step k (its inputs as env.step gathers them) into the plan's
 * terms buffer; sense_observe of step k has run. */
static void reward_terms(const int64_t* p, long k) {
  const mjData* d = (const mjData*)(intptr_t)p[P_DATA];
  const double* out = (const double*)(intptr_t)p[P_OUT];
  const double* w = (const double*)(intptr_t)p[P_REWARD];
  const double* ref_dof = (const double*)(intptr_t)p[P_REF_DOF] + N_DOFS * k;
  const double* ref_vel = (const double*)(intptr_t)p[P_REF_VEL] + N_DOFS * k;
  const double* ref_tips = (const double*)(intptr_t)p[P_REF_TIPS] + 3 * N_TIPS * k;
  double* drift_state = (double*)(intptr_t)p[P_DRIFT];
  double* r = (double*)(intptr_t)p[P_TERMS];
  const int64_t* start = p + P_JOINT_START;
  double dof[N_DOFS], vel[N_DOFS];
  for (int i = 0; i < N_DOFS; i++) {
    dof[i] = d->qpos[p[P_DOF_QPOS + i]];
    vel[i] = d->qvel[p[P_DOF_QVEL + i]];
  }
  const double phase = (double)k / (double)p[P_N_STEPS];
  r[T_P] = fmax(0.0, 1.0 - per_joint_norm(dof, ref_dof, start) / w[W_MAX_POSE_DEV]); /* eq. 7 */
  r[T_V] = fmax(0.0, 1.0 - per_joint_norm(vel, ref_vel, start) / w[W_MAX_VEL_DEV]);  /* eq. 8 */
  double tip_err = 0.0;
  for (int i = 0; i < N_TIPS; i++) {
    const double* a = out + O_TIPS + 3 * i;
    const double* b = ref_tips + 3 * i;
    tip_err += sqrt((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]) + (a[2] - b[2]) * (a[2] - b[2]));
  }
  r[T_E] = fmax(0.0, 1.0 - tip_err / (w[W_POSE_TOLERANCE] * w[W_FINGER_LENGTH_SUM])); /* eq. 9 */
  const double size = w[W_OBJECT_SIZE];
  double far = 0.0;
  int n_free = 0;
  for (int i = 0; i < N_TIPS; i++) {
    if (out[O_TOUCHING + i] > 0.5) continue;
    far += clamp(out[O_TIP_DIST + i], 0.0, size);
    n_free++;
  }
  r[T_RHO] = -far / (N_TIPS * size);                        /* eq. 11 */
  r[T_C] = -fmin(out[O_CENTROID], size) / size;              /* eq. 13 */
  r[T_A] = phase >= w[W_HANG_PHASE] ? -w[W_HANG_PENALTY] * n_free : 0.0; /* eq. 12 */
  r[T_IMITATION] = w[W_P] * r[T_P] + w[W_V] * r[T_V] + w[W_E] * r[T_E];           /* eq. 6 */
  r[T_ADAPTIVE] = w[W_RHO] * r[T_RHO] + w[W_C] * r[T_C] + w[W_A] * r[T_A];        /* eq. 10 */
  r[T_W_IMITATION] = w[W_IMITATION];
  r[T_W_ADAPTIVE] = w[W_RAMP] > 0.5 ? w[W_ADAPTIVE] * fmin(phase / w[W_PHI_TRANS], 1.0) : w[W_ADAPTIVE]; /* eq. 5 */
  double drift = 0.0;
  if (k >= p[P_LIFT_STEP]) { /* r_h: the object's drift in the palm frame since lift start */
    const mjtNum* o = d->xpos + 3 * p[P_OBJECT_BODY];
    const mjtNum* palm = d->xpos + 3 * p[P_PALM];
    double rel[3] = {o[0] - palm[0], o[1] - palm[1], o[2] - palm[2]};
    if (k == p[P_LIFT_STEP] || drift_state[3] == 0.0) {
      memcpy(drift_state, rel, sizeof(rel));
      drift_state[3] = 1.0;
    }
    double e0 = rel[0] - drift_state[0], e1 = rel[1] - drift_state[1], e2 = rel[2] - drift_state[2];
    drift = sqrt(e0 * e0 + e1 * e1 + e2 * e2);
  }
  r[T_H] = -fmin(drift, w[W_DRIFT_CAP]) / w[W_DRIFT_CAP];
  r[T_W_HOLD] = w[W_HOLD];
  r[T_PEN] = -fmin(fmax(out[O_PENETRATION] - w[W_PEN_FREE], 0.0), w[W_PEN_SPAN]) / w[W_PEN_SPAN];
  r[T_W_PEN] = w[W_PEN];
  r[T_TOTAL] = r[T_W_IMITATION] * r[T_IMITATION] + r[T_W_ADAPTIVE] * r[T_ADAPTIVE] + w[W_HOLD] * r[T_H] +
               w[W_PEN] * r[T_PEN]; /* eq. 4, plus the terms beyond the paper */
}

/* Row t of the plan's record (if it has one) from control step t's state and sensing, and
 * its terms when the reward of step t was just computed. */
static void record(const int64_t* p, long t, int with_terms) {
  double* row = (double*)(intptr_t)p[P_RECORD];
  if (row == NULL) return;
  row += (int64_t)K_SIZE * t;
  const mjData* d = (const mjData*)(intptr_t)p[P_DATA];
  const double* out = (const double*)(intptr_t)p[P_OUT];
  for (int i = 0; i < N_DOFS; i++) row[K_DOF + i] = d->qpos[p[P_DOF_QPOS + i]];
  memcpy(row + K_PALM, d->xpos + 3 * p[P_PALM], sizeof(double) * 3);
  memcpy(row + K_OBJECT_POS, d->xpos + 3 * p[P_OBJECT_BODY], sizeof(double) * 3);
  memcpy(row + K_OBJECT_QUAT, d->xquat + 4 * p[P_OBJECT_BODY], sizeof(double) * 4);
  memcpy(row + K_TOUCHING, out + O_TOUCHING, sizeof(double) * N_TIPS);
  row[K_CENTROID] = out[O_CENTROID];
  row[K_PENETRATION] = out[O_PENETRATION];
  if (with_terms) memcpy(row + K_TERMS, (const double*)(intptr_t)p[P_TERMS], sizeof(double) * T_SIZE);
  double* obs = (double*)(intptr_t)p[P_RECORD_OBS];
  if (obs != NULL) {
    const int64_t size = p[P_RECORD_OBS_SIZE];
    memcpy(obs + size * t, (const double*)(intptr_t)p[P_OBS], sizeof(double) * (size_t)size);
  }
}

static const int64_t* plan_arg(PyObject* const* args, Py_ssize_t nargs, long* t, int* flag, const char* name) {
  if (nargs != 3) {
    PyErr_Format(PyExc_TypeError, "%s(plan_address, t, flag) takes 3 arguments", name);
    return NULL;
  }
  const int64_t* p = (const int64_t*)PyLong_AsVoidPtr(args[0]);
  *t = PyLong_AsLong(args[1]);
  *flag = PyObject_IsTrue(args[2]);
  if (PyErr_Occurred()) return NULL;
  if (p == NULL) {
    PyErr_Format(PyExc_ValueError, "%s: null plan", name);
    return NULL;
  }
  return p;
}

static PyObject* sense(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  long t;
  int first;
  const int64_t* p = plan_arg(args, nargs, &t, &first, "sense");
  if (p == NULL) return NULL;
  sense_observe(p, t, first);
  record(p, t, 0);
  Py_RETURN_NONE;
}

/* The guard against mju_error (see the top of this file). Thread-local: each thread that
 * steps physics with the GIL released has its own jump target and message. */
static _Thread_local jmp_buf* guard_target = NULL;
static _Thread_local char guard_message[1200];
static mjfLogHandler forward_handler = NULL;

static void guard_handler(const mjLogMessage* msg) {
  if (msg->level == mjLOG_ERROR && guard_target != NULL) {
    if (msg->func != NULL) {
      snprintf(guard_message, sizeof(guard_message), "%s: %s", msg->func, msg->subject);
    } else {
      snprintf(guard_message, sizeof(guard_message), "%s", msg->subject);
    }
    longjmp(*guard_target, 1);
  }
  if (forward_handler != NULL) forward_handler(msg);
}

/* n physics steps; 0, or 1 when MuJoCo raised a fatal error (guard_message says which; the
 * mjData is then unusable until reset). Runs without the GIL. */
static int guarded_steps(const mjModel* m, mjData* d, int64_t n) {
  jmp_buf target;
  if (setjmp(target) != 0) {
    guard_target = NULL;
    return 1;
  }
  guard_target = &target;
  for (int64_t k = 0; k < n; k++) mj_step(m, d);
  guard_target = NULL;
  return 0;
}

static PyObject* fatal_message(PyObject* self, PyObject* unused) {
  (void)self;
  (void)unused;
  return PyUnicode_DecodeUTF8(guard_message, (Py_ssize_t)strlen(guard_message), "replace");
}

static int bad_state_warnings(const mjData* d) {
  return d->warning[mjWARN_BADQPOS].number + d->warning[mjWARN_BADQVEL].number +
         d->warning[mjWARN_BADQACC].number;
}

/* advance()'s work after its action check, without the GIL: 0, 2 (diverged) or 3 (fatal). */
static int step_sense_record(const int64_t* p, long t, int reward) {
  const mjModel* m = (const mjModel*)(intptr_t)p[P_MODEL];
  mjData* d = (mjData*)(intptr_t)p[P_DATA];
  const double* reals = (const double*)(intptr_t)p[P_REALS];
  int before = bad_state_warnings(d);
  if (guarded_steps(m, d, p[P_SUBSTEPS])) return 3;
  int diverged = bad_state_warnings(d) > before;
  const double max_qvel = reals[R_MAX_QVEL];
  for (int i = 0; i < m->nv && !diverged; i++) {
    if (!(d->qvel[i] <= max_qvel && d->qvel[i] >= -max_qvel)) diverged = 1; /* NaN too */
  }
  for (int i = 0; i < m->nq && !diverged; i++) {
    if (!isfinite(d->qpos[i])) diverged = 1;
  }
  if (diverged) return 2;
  sense_observe(p, t + 1, 0);
  const int with_terms = reward && p[P_REWARD] != 0;
  if (with_terms) reward_terms(p, t + 1);
  record(p, t + 1, with_terms);
  return 0;
}

/* env.step's physics for control step t -> t + 1: the plan's action buffer (20 DoF
 * velocities, rad/s) clipped into the finger servos, the wrist's targets for step t + 1,
 * SUBSTEPS physics steps, the divergence check of env._check_divergence, then sense_observe
 * and, with ``reward`` true and the plan holding a reward, reward_terms of step t + 1.
 * 0; 1 if the action is not finite (nothing was changed); 2 if the simulation diverged; 3
 * if MuJoCo raised a fatal error (fatal_message() has it). Touches no Python object. */
static int act_step(const int64_t* p, long t, int reward) {
  mjData* d = (mjData*)(intptr_t)p[P_DATA];
  const double* action = (const double*)(intptr_t)p[P_ACTION];
  const double* wrist = (const double*)(intptr_t)p[P_WRIST];
  const double* reals = (const double*)(intptr_t)p[P_REALS];
  for (int i = 0; i < N_DOFS; i++) {
    if (!isfinite(action[i])) return 1;
  }
  const double bound = reals[R_MAX_DOF_SPEED];
  mjtNum* ctrl = d->ctrl + p[P_FINGER_ACT_START];
  for (int i = 0; i < N_DOFS; i++) {
    double a = action[i];
    ctrl[i] = a < -bound ? -bound : (a > bound ? bound : a);
  }
  for (int j = 0; j < 3; j++) d->ctrl[p[P_WRIST_ACT_START] + j] = wrist[3 * (t + 1) + j];
  return step_sense_record(p, t, reward);
}

/* advance(plan_address, t, reward): act_step without the GIL. */
static PyObject* advance(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  long t;
  int reward;
  const int64_t* p = plan_arg(args, nargs, &t, &reward, "advance");
  if (p == NULL) return NULL;
  int code;
  Py_BEGIN_ALLOW_THREADS
  code = act_step(p, t, reward);
  Py_END_ALLOW_THREADS
  return PyLong_FromLong(code);
}

/* kinematics_tips(model, data, dof_qpos, dofs, n, tip_geom, out): for each of n DoF rows
 * (float64 [n, 20], written at the int64 qpos addresses dof_qpos [20]), mj_kinematics and
 * the 5 geoms tip_geom's (int64 [5]) world positions into out (float64 [n, 5, 3]); without
 * the GIL. env.reference_tips: the reference's fingertips on one hand. */
static PyObject* kinematics_tips(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  if (nargs != 7) {
    PyErr_SetString(PyExc_TypeError, "kinematics_tips(model, data, dof_qpos, dofs, n, tip_geom, out) takes 7 arguments");
    return NULL;
  }
  const mjModel* m = (const mjModel*)PyLong_AsVoidPtr(args[0]);
  mjData* d = (mjData*)PyLong_AsVoidPtr(args[1]);
  const int64_t* qadr = (const int64_t*)PyLong_AsVoidPtr(args[2]);
  const double* dofs = (const double*)PyLong_AsVoidPtr(args[3]);
  const long n = PyLong_AsLong(args[4]);
  const int64_t* tips = (const int64_t*)PyLong_AsVoidPtr(args[5]);
  double* out = (double*)PyLong_AsVoidPtr(args[6]);
  if (PyErr_Occurred()) return NULL;
  if (m == NULL || d == NULL || qadr == NULL || dofs == NULL || tips == NULL || out == NULL) {
    PyErr_SetString(PyExc_ValueError, "kinematics_tips: null address");
    return NULL;
  }
  Py_BEGIN_ALLOW_THREADS
  for (long k = 0; k < n; k++) {
    for (int i = 0; i < N_DOFS; i++) d->qpos[qadr[i]] = dofs[N_DOFS * k + i];
    mj_kinematics(m, d);
    for (int f = 0; f < N_TIPS; f++) memcpy(out + 3 * (N_TIPS * k + f), d->geom_xpos + 3 * tips[f], sizeof(double) * 3);
  }
  Py_END_ALLOW_THREADS
  Py_RETURN_NONE;
}

/* advance_batch(plans, n, actions, ts, reward, codes, obs, obs_size, terms): advance for n
 * episodes in one call without the GIL (the trainer's shard of environments): episode i's
 * plan at plans[i] (int64 addresses), its action row i of actions (float64 [n, 20]), its
 * step ts[i]; codes[i] (int64) is advance's code and, where it is 0, row i of obs (float32
 * [n, obs_size]) is the step's observation and, with reward, row i of terms (float32 [n,
 * T_SIZE]) its reward terms. */
static PyObject* advance_batch(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  if (nargs != 9) {
    PyErr_SetString(PyExc_TypeError,
                    "advance_batch(plans, n, actions, ts, reward, codes, obs, obs_size, terms) takes 9 arguments");
    return NULL;
  }
  const int64_t* plans = (const int64_t*)PyLong_AsVoidPtr(args[0]);
  const long n = PyLong_AsLong(args[1]);
  const double* actions = (const double*)PyLong_AsVoidPtr(args[2]);
  const int64_t* ts = (const int64_t*)PyLong_AsVoidPtr(args[3]);
  const int reward = PyObject_IsTrue(args[4]);
  int64_t* codes = (int64_t*)PyLong_AsVoidPtr(args[5]);
  float* obs = (float*)PyLong_AsVoidPtr(args[6]);
  const long obs_size = PyLong_AsLong(args[7]);
  float* terms = (float*)PyLong_AsVoidPtr(args[8]);
  if (PyErr_Occurred()) return NULL;
  if (plans == NULL || actions == NULL || ts == NULL || codes == NULL || obs == NULL || terms == NULL) {
    PyErr_SetString(PyExc_ValueError, "advance_batch: null address");
    return NULL;
  }
  Py_BEGIN_ALLOW_THREADS
  for (long i = 0; i < n; i++) {
    const int64_t* p = (const int64_t*)(intptr_t)plans[i];
    memcpy((double*)(intptr_t)p[P_ACTION], actions + N_DOFS * i, sizeof(double) * N_DOFS);
    const int code = act_step(p, (long)ts[i], reward);
    codes[i] = code;
    if (code != 0) continue;
    const double* o = (const double*)(intptr_t)p[P_OBS];
    for (long k = 0; k < obs_size; k++) obs[obs_size * i + k] = (float)o[k];
    if (reward && p[P_REWARD] != 0) {
      const double* r = (const double*)(intptr_t)p[P_TERMS];
      for (int k = 0; k < T_SIZE; k++) terms[T_SIZE * i + k] = (float)r[k];
    }
  }
  Py_END_ALLOW_THREADS
  Py_RETURN_NONE;
}

/* The policy network (net.PolicyNet): the graph trainer/export.py writes, computed in
 * float32 as onnxruntime computes it: the observation normaliser clip((x - mean) / std), a
 * tanh MLP, and the action head clip(ref[clip(round(x[phase] * scale))] + k u, +/- bound).
 * policy.OnnxPolicy checks every network against onnxruntime when it loads (to 1e-4 rad/s;
 * the order of the float32 sums differs). Net plan: int64 entries N_* below, one NL_*
 * block per layer; its reals are float32 NR_*. Read-only while it runs: one net may run in
 * several threads at once (the scratch is on the stack). */
enum { N_IN = 0, N_OUT, N_LAYERS, N_MEAN, N_STD, N_REALS, N_REF, N_REF_ROWS, N_LAYER0 };
enum { NL_W = 0, NL_B, NL_IN, NL_OUT, NL_SIZE }; /* W transposed: float32 [in, out] */
enum {
  NR_CLIP_LO = 0, NR_CLIP_HI, NR_PHASE_INDEX, NR_PHASE_SCALE, NR_STEP_LO, NR_STEP_HI, NR_SCALE,
  NR_BOUND_LO, NR_BOUND_HI, NR_SIZE
};
#define NET_MAX_LAYERS 8
#define NET_MAX_WIDTH 1024
#define NET_SIZE (N_LAYER0 + NET_MAX_LAYERS * NL_SIZE)

static inline float clipf(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* y[j0 .. j0 + T) = b + x[in] W^T for a tile of T outputs held in registers, each y[j]
 * summed input by input in order: the loop over the tile vectorises without reassociating
 * any sum, so every vector width gives the same bits. */
#define DENSE_TILE(T)                                                                      \
  static inline void dense_tile_##T(const float* restrict wt, const float* restrict b,    \
                                    const float* restrict x, float* restrict y, int64_t in, \
                                    int64_t out, int64_t j0) {                             \
    float acc[T];                                                                          \
    for (int jj = 0; jj < T; jj++) acc[jj] = b[j0 + jj];                                   \
    for (int64_t i = 0; i < in; i++) {                                                     \
      const float xi = x[i];                                                               \
      const float* restrict row = wt + i * out + j0;                                       \
      for (int jj = 0; jj < T; jj++) acc[jj] += row[jj] * xi;                              \
    }                                                                                      \
    for (int jj = 0; jj < T; jj++) y[j0 + jj] = acc[jj];                                   \
  }
DENSE_TILE(32)
DENSE_TILE(4)

/* y[out] = b + x[in] W^T (W transposed: float32 [in, out]). target_clones: AVX2 where the
 * CPU has it (the same bits: no fused multiply-add, -ffp-contract=off), SSE2 elsewhere. */
__attribute__((optimize("O3"), target_clones("avx2", "default"))) static void dense(
    const float* restrict wt, const float* restrict b, const float* restrict x, float* restrict y,
    int64_t in, int64_t out) {
  int64_t j0 = 0;
  for (; j0 + 32 <= out; j0 += 32) dense_tile_32(wt, b, x, y, in, out, j0);
  for (; j0 + 4 <= out; j0 += 4) dense_tile_4(wt, b, x, y, in, out, j0);
  for (; j0 < out; j0++) {
    float acc = b[j0];
    for (int64_t i = 0; i < in; i++) acc += wt[i * out + j0] * x[i];
    y[j0] = acc;
  }
}

/* y = tanh(y), elementwise, to 1.4e-7 absolute (tests/test_net.py; libm's tanhf took 27 ns a
 * value here, as long as the rest of the network): (e - 1) / (e + 1) with e = exp(2x),
 * 2^k times a degree-6 polynomial of the remainder, |x| clamped to 9 (tanh 9 is 1 in
 * float32). Vectorises as dense does, with the same bits at every width. */
__attribute__((optimize("O3"), target_clones("avx2", "default"))) static void tanh_inplace(
    float* restrict y, int64_t n) {
  for (int64_t j = 0; j < n; j++) {
    const float x = clipf(y[j], -9.0f, 9.0f);
    const float v = 2.0f * x;
    const float k = (v * 1.44269504088896341f + 12582912.0f) - 12582912.0f; /* round(v / ln 2) */
    const float r = (v - k * 0.693145751953125f) - k * 1.428606765330187e-06f; /* v - k ln 2 */
    float p = 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const int32_t bits = ((int32_t)k + 127) << 23; /* 2^k, |k| <= 26 */
    float two_k;
    memcpy(&two_k, &bits, sizeof two_k);
    const float e = p * two_k;
    y[j] = (e - 1.0f) / (e + 1.0f);
  }
}

/* obs (float64 [N_IN]) -> action (float64 [N_OUT], rad/s). */
static void net_forward(const int64_t* n, const double* obs, double* action) {
  const float* r = (const float*)(intptr_t)n[N_REALS];
  const float* mean = (const float*)(intptr_t)n[N_MEAN];
  const float* std = (const float*)(intptr_t)n[N_STD];
  float a[NET_MAX_WIDTH], b[NET_MAX_WIDTH];
  float *x = a, *y = b;
  const int64_t in = n[N_IN], layers = n[N_LAYERS];
  for (int64_t i = 0; i < in; i++) x[i] = clipf(((float)obs[i] - mean[i]) / std[i], r[NR_CLIP_LO], r[NR_CLIP_HI]);
  for (int64_t l = 0; l < layers; l++) {
    const int64_t* L = n + N_LAYER0 + NL_SIZE * l;
    dense((const float*)(intptr_t)L[NL_W], (const float*)(intptr_t)L[NL_B], x, y, L[NL_IN], L[NL_OUT]);
    if (l + 1 < layers) tanh_inplace(y, L[NL_OUT]);
    float* swap = x;
    x = y;
    y = swap;
  }
  /* the head: the reference's velocity at the phase's control step, plus the scaled output */
  const float phase = (float)obs[(int64_t)r[NR_PHASE_INDEX]] * r[NR_PHASE_SCALE];
  float step = clipf(nearbyintf(phase), r[NR_STEP_LO], r[NR_STEP_HI]);
  int64_t k = isfinite(step) ? (int64_t)step : 0;
  k = k < 0 ? 0 : (k >= n[N_REF_ROWS] ? n[N_REF_ROWS] - 1 : k); /* in bounds whatever the input */
  const int64_t out = n[N_OUT];
  const float* ref = (const float*)(intptr_t)n[N_REF] + k * out;
  for (int64_t j = 0; j < out; j++) {
    action[j] = (double)clipf(ref[j] + x[j] * r[NR_SCALE], r[NR_BOUND_LO], r[NR_BOUND_HI]);
  }
}

static const int64_t* address_arg(PyObject* arg, const char* name) {
  const int64_t* p = (const int64_t*)PyLong_AsVoidPtr(arg);
  if (p == NULL && !PyErr_Occurred()) PyErr_Format(PyExc_ValueError, "%s: null address", name);
  return p;
}

/* net_act(net_address, obs_address, action_address, batch): net_forward over ``batch``
 * rows (float64 [batch, N_IN] -> float64 [batch, N_OUT]). */
static PyObject* net_act(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  if (nargs != 4) {
    PyErr_SetString(PyExc_TypeError, "net_act(net_address, obs_address, action_address, batch) takes 4 arguments");
    return NULL;
  }
  const int64_t* n = address_arg(args[0], "net_act");
  const double* obs = (const double*)address_arg(args[1], "net_act");
  double* action = (double*)address_arg(args[2], "net_act");
  const long batch = PyLong_AsLong(args[3]);
  if (n == NULL || obs == NULL || action == NULL || PyErr_Occurred()) return NULL;
  Py_BEGIN_ALLOW_THREADS
  for (long i = 0; i < batch; i++) net_forward(n, obs + n[N_IN] * i, action + n[N_OUT] * i);
  Py_END_ALLOW_THREADS
  Py_RETURN_NONE;
}

/* run(plan_address, net_address, t, n, reward): the closed loop for up to n control steps
 * from step t, without the GIL: the net's action from the plan's observation, then
 * act_step. (code, steps taken): code 0 after n steps, or act_step's code at the step that
 * stopped (1: the net's action was not finite), that step not counted. env.Kernel.run
 * checks that the net reads the episode's observation layout. */
static PyObject* run(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  if (nargs != 5) {
    PyErr_SetString(PyExc_TypeError, "run(plan_address, net_address, t, n, reward) takes 5 arguments");
    return NULL;
  }
  const int64_t* p = address_arg(args[0], "run");
  const int64_t* net = address_arg(args[1], "run");
  const long t0 = PyLong_AsLong(args[2]);
  const long n = PyLong_AsLong(args[3]);
  const int reward = PyObject_IsTrue(args[4]);
  if (p == NULL || net == NULL || PyErr_Occurred()) return NULL;
  int code = 0;
  long k = 0;
  Py_BEGIN_ALLOW_THREADS
  for (; k < n; k++) {
    net_forward(net, (const double*)(intptr_t)p[P_OBS], (double*)(intptr_t)p[P_ACTION]);
    code = act_step(p, t0 + k, reward);
    if (code != 0) break;
  }
  Py_END_ALLOW_THREADS
  return Py_BuildValue("(il)", code, k);
}

/* The physics floor of the benchmark (bench/server.py): env.step's servo targets and
 * SUBSTEPS physics steps for control steps t = 0 .. n - 1, with the actions given (float64
 * [n, 20], rad/s, already within bounds), and nothing else: no checks, no sensing. It steps
 * the physics exactly as advance() does, so the two time the same mj_step calls. Returns 0,
 * or 3 if MuJoCo raised a fatal error, as advance(). */
static PyObject* replay(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  if (nargs != 3) {
    PyErr_SetString(PyExc_TypeError, "replay(plan_address, actions_address, n) takes 3 arguments");
    return NULL;
  }
  const int64_t* p = (const int64_t*)PyLong_AsVoidPtr(args[0]);
  const double* actions = (const double*)PyLong_AsVoidPtr(args[1]);
  long n = PyLong_AsLong(args[2]);
  if (PyErr_Occurred()) return NULL;
  if (p == NULL || actions == NULL) {
    PyErr_SetString(PyExc_ValueError, "replay: null address");
    return NULL;
  }
  const mjModel* m = (const mjModel*)(intptr_t)p[P_MODEL];
  mjData* d = (mjData*)(intptr_t)p[P_DATA];
  const double* wrist = (const double*)(intptr_t)p[P_WRIST];
  const int64_t substeps = p[P_SUBSTEPS];
  int failed = 0;
  Py_BEGIN_ALLOW_THREADS
  for (long t = 0; t < n && !failed; t++) {
    memcpy(d->ctrl + p[P_FINGER_ACT_START], actions + N_DOFS * t, sizeof(double) * N_DOFS);
    for (int j = 0; j < 3; j++) d->ctrl[p[P_WRIST_ACT_START] + j] = wrist[3 * (t + 1) + j];
    failed = guarded_steps(m, d, substeps);
  }
  Py_END_ALLOW_THREADS
  return PyLong_FromLong(failed ? 3 : 0);
}

/* The layouts, by name, for env.Kernel: plan entries, output offsets, sizes. */
static PyObject* layout(PyObject* self, PyObject* unused) {
  (void)self;
  (void)unused;
  static const struct {
    const char* name;
    int value;
  } entries[] = {
      {"model", P_MODEL}, {"data", P_DATA}, {"out", P_OUT}, {"obs", P_OBS}, {"prev", P_PREV},
      {"pair_tip", P_PAIR_TIP}, {"pair_hand", P_PAIR_HAND}, {"tip_mass", P_TIP_MASS},
      {"reals", P_REALS}, {"n_steps", P_N_STEPS}, {"palm", P_PALM}, {"object_body", P_OBJECT_BODY},
      {"object_geom", P_OBJECT_GEOM}, {"object_ngeom", P_OBJECT_NGEOM}, {"stride", P_STRIDE}, {"off_phase", P_OFF_PHASE},
      {"off_scale", P_OFF_SCALE}, {"off_tip_distance_sum", P_OFF_TIPSUM},
      {"off_centroid_distance", P_OFF_CENTROID}, {"off_joint_pos", P_OFF_JOINT_POS},
      {"off_joint_vel", P_OFF_JOINT_VEL}, {"off_tip_to_surface", P_OFF_TIP_TO_SURFACE},
      {"obs_size", P_OBS_SIZE}, {"action", P_ACTION}, {"wrist", P_WRIST},
      {"finger_act_start", P_FINGER_ACT_START}, {"wrist_act_start", P_WRIST_ACT_START},
      {"substeps", P_SUBSTEPS}, {"tip_geom", P_TIP_GEOM}, {"joint_body", P_JOINT_BODY},
      {"dof_qpos", P_DOF_QPOS}, {"dof_qvel", P_DOF_QVEL}, {"angle_idx", P_ANGLE_IDX},
      {"rate_idx", P_RATE_IDX}, {"joint_start", P_JOINT_START}, {"general", P_GENERAL},
      {"palm_geom", P_PALM_GEOM}, {"off_object_extents", P_OFF_EXTENTS},
      {"off_object_axes", P_OFF_AXES}, {"off_up", P_OFF_UP}, {"off_approach_axis", P_OFF_APPROACH},
      {"off_palm_to_surface", P_OFF_PALM_SURFACE}, {"general_size", G_SIZE},
      {"reward", P_REWARD}, {"ref_dof", P_REF_DOF}, {"ref_vel", P_REF_VEL},
      {"ref_tips", P_REF_TIPS}, {"terms", P_TERMS}, {"drift", P_DRIFT},
      {"lift_step", P_LIFT_STEP}, {"reward_size", W_SIZE}, {"n_terms", T_SIZE},
      {"record", P_RECORD}, {"record_obs", P_RECORD_OBS}, {"record_obs_size", P_RECORD_OBS_SIZE},
      {"record_dof", K_DOF}, {"record_palm", K_PALM}, {"record_object_pos", K_OBJECT_POS},
      {"record_object_quat", K_OBJECT_QUAT}, {"record_touching", K_TOUCHING},
      {"record_centroid", K_CENTROID}, {"record_penetration", K_PENETRATION},
      {"record_terms", K_TERMS}, {"record_size", K_SIZE},
      {"term_r_p", T_P}, {"term_r_v", T_V}, {"term_r_e", T_E}, {"term_r_rho", T_RHO},
      {"term_r_c", T_C}, {"term_r_a", T_A}, {"term_imitation", T_IMITATION},
      {"term_adaptive", T_ADAPTIVE}, {"term_w_imitation", T_W_IMITATION},
      {"term_w_adaptive", T_W_ADAPTIVE}, {"term_r_h", T_H}, {"term_w_hold", T_W_HOLD},
      {"term_r_pen", T_PEN}, {"term_w_pen", T_W_PEN}, {"term_total", T_TOTAL},
      {"plan_size", P_SIZE}, {"out_joint_pos", O_JOINT_POS},
      {"out_tips", O_TIPS}, {"out_tip_vec", O_TIP_VEC}, {"out_tip_distance", O_TIP_DIST},
      {"out_touching", O_TOUCHING}, {"out_centroid", O_CENTROID},
      {"out_penetration", O_PENETRATION}, {"out_size", O_SIZE}, {"reals_size", R_DISTMAX + 1},
      {"mj_version", mjVERSION_HEADER}, {"n_tips", N_TIPS}, {"n_joints", N_JOINTS},
      {"n_dofs", N_DOFS},
      {"net_in", N_IN}, {"net_out", N_OUT}, {"net_layers", N_LAYERS}, {"net_mean", N_MEAN},
      {"net_std", N_STD}, {"net_reals", N_REALS}, {"net_ref", N_REF}, {"net_ref_rows", N_REF_ROWS},
      {"net_layer0", N_LAYER0}, {"net_layer_w", NL_W}, {"net_layer_b", NL_B}, {"net_layer_in", NL_IN},
      {"net_layer_out", NL_OUT}, {"net_layer_size", NL_SIZE}, {"net_size", NET_SIZE},
      {"net_max_layers", NET_MAX_LAYERS}, {"net_max_width", NET_MAX_WIDTH},
      {"net_clip_lo", NR_CLIP_LO}, {"net_clip_hi", NR_CLIP_HI}, {"net_phase_index", NR_PHASE_INDEX},
      {"net_phase_scale", NR_PHASE_SCALE}, {"net_step_lo", NR_STEP_LO}, {"net_step_hi", NR_STEP_HI},
      {"net_scale", NR_SCALE}, {"net_bound_lo", NR_BOUND_LO}, {"net_bound_hi", NR_BOUND_HI},
      {"net_reals_size", NR_SIZE},
  };
  PyObject* out = PyDict_New();
  if (out == NULL) return NULL;
  for (size_t i = 0; i < sizeof(entries) / sizeof(entries[0]); i++) {
    PyObject* v = PyLong_FromLong(entries[i].value);
    if (v == NULL || PyDict_SetItemString(out, entries[i].name, v) < 0) {
      Py_XDECREF(v);
      Py_DECREF(out);
      return NULL;
    }
    Py_DECREF(v);
  }
  return out;
}

static PyMethodDef methods[] = {
    {"sense", (PyCFunction)(void (*)(void))sense, METH_FASTCALL,
     "sense(plan_address, t, first): env.sense and env.observe of control step t into the plan's buffers."},
    {"advance", (PyCFunction)(void (*)(void))advance, METH_FASTCALL,
     "advance(plan_address, t, reward): env.step's physics and checks, then sense (and the reward); 0, 1 (bad action), 2 (diverged) or 3 (MuJoCo error)."},
    {"replay", (PyCFunction)(void (*)(void))replay, METH_FASTCALL,
     "replay(plan_address, actions_address, n): the physics of n control steps alone (the benchmark's floor); 0 or 3."},
    {"kinematics_tips", (PyCFunction)(void (*)(void))kinematics_tips, METH_FASTCALL,
     "kinematics_tips(model, data, dof_qpos, dofs, n, tip_geom, out): fingertips of n DoF rows by mj_kinematics."},
    {"advance_batch", (PyCFunction)(void (*)(void))advance_batch, METH_FASTCALL,
     "advance_batch(plans, n, actions, ts, reward, codes, obs, obs_size, terms): advance for n episodes in one call."},
    {"net_act", (PyCFunction)(void (*)(void))net_act, METH_FASTCALL,
     "net_act(net_address, obs_address, action_address, batch): the policy network on batch observations."},
    {"run", (PyCFunction)(void (*)(void))run, METH_FASTCALL,
     "run(plan_address, net_address, t, n, reward): the closed loop with the policy network for up to n control steps; (code, steps)."},
    {"fatal_message", fatal_message, METH_NOARGS,
     "The last MuJoCo fatal error this thread's guarded physics met."},
    {"layout", layout, METH_NOARGS, "The plan and output layouts this module was built with."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_step", NULL, -1, methods};

PyMODINIT_FUNC PyInit__step(void) {
  PyObject* mod = PyModule_Create(&module);
  if (mod == NULL) return NULL;
  /* Once per process (a second import of the module would find its own handler). */
  if (forward_handler == NULL) {
    mjfLogHandler previous = mju_setLogHandler(guard_handler);
    forward_handler = previous == guard_handler ? NULL : previous;
  }
  return mod;
}
