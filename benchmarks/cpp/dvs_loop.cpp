// The compiled reference of `jdvs bench`: one jdvs member's closed loop as a
// speed-minded researcher writes it in C++17 with fixed-size Eigen types.
//
// The loop is jdvs.reference.make_loop's (sim.SimSettings, control="sampled",
// semi-implicit Euler): plant step dt, the law every step, an image every
// camera_every steps, the law sees the one camera_latency frames old, its
// velocity the difference of the last two, compared with s_d at the image's
// exposure time; torque clipped at tau_max; no noise, friction, DFC or
// manipulability term. The law is Eq. 24 of the paper without DFC,
//
//     tau = R B^+ b + C qd + G + R (I - B^+ B) R^-1 (-k_Dr qd),
//     R = M^(a/2) D^(-1/2),  B = L_J M^-1 R,  b = s_d'' + K_D e' + K_P e - L_J' qd,
//
// with the mass matrix from the link Jacobians (CRBA's result), C qd + G by
// recursive Newton-Euler, and L_J' qd in closed form: the time derivative of
// the camera Jacobian and of the point's interaction matrix along qd (what
// jdvs gets from forward-mode AD). Revolute joints; N joints and P image
// points are compile-time sizes (-DJDVS_N, -DJDVS_P).
//
// Usage: dvs_loop INPUT --members B --threads T --repeats R [--trace FILE]
// INPUT is the whitespace-separated numbers written by jdvs/reference_cpp.py
// (its order is _write_input's). Prints one JSON line: the best time of R
// runs of B members split over T threads, and the members' final q. --trace
// writes member 0's q after every step (steps + 1 rows of N doubles, binary).

#include <Eigen/Dense>

#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#ifndef JDVS_N
#define JDVS_N 3
#endif
#ifndef JDVS_P
#define JDVS_P 1
#endif

constexpr int N = JDVS_N;  // joints
constexpr int K = 2 * JDVS_P;  // image coordinates
constexpr int P = JDVS_P;

using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;
using Mat4 = Eigen::Matrix4d;
using VecN = Eigen::Matrix<double, N, 1>;
using MatN = Eigen::Matrix<double, N, N>;
using VecK = Eigen::Matrix<double, K, 1>;
using MatKN = Eigen::Matrix<double, K, N>;
using MatNK = Eigen::Matrix<double, N, K>;
using MatK = Eigen::Matrix<double, K, K>;
using Mat6N = Eigen::Matrix<double, 6, N>;
using Vec6 = Eigen::Matrix<double, 6, 1>;

struct Arm {
  std::array<Mat4, N> origin;
  std::array<Mat3, N> K1, K2;  // [axis]x and its square: Rodrigues without rebuilding them
  std::array<Vec3, N> axis, com;
  std::array<double, N> mass;
  std::array<Mat3, N> inertia;
  VecN armature;
  Vec3 gravity;
  Mat4 tool;
};

struct Law {
  double fu, fv, u0, v0;
  double a, k_Dr, depth_scale;
  VecN D, tau_max;
  VecK K_P, K_D;
  std::array<Vec3, P> targets;
};

struct Path {  // s_d(t) = centre + sum_h cos(h th) a_h + sin(h th) b_h, th = omega t + phase
  VecK centre;
  std::vector<VecK> cos_coef, sin_coef;
  double omega, phase;
};

struct Run {
  VecN q0, qd0;
  double dt;
  long steps;
  int camera_every, camera_latency;
};

// Rodrigues: rotation by `angle` about joint i's unit axis.
static Mat3 rotation(const Arm& arm, int i, double angle) {
  return Mat3::Identity() + std::sin(angle) * arm.K1[i] + (1 - std::cos(angle)) * arm.K2[i];
}

// World poses of the links (after their joint) and of the camera.
struct Kinematics {
  std::array<Mat3, N> R;
  std::array<Vec3, N> p, z;  // link origin, joint axis (world)
  std::array<Mat3, N> I;     // link inertia about its COM (world axes)
  Mat3 Rc;
  Vec3 pc;
};

static Kinematics kinematics(const Arm& arm, const VecN& q) {
  Kinematics k;
  Mat3 R = Mat3::Identity();
  Vec3 p = Vec3::Zero();
  for (int i = 0; i < N; ++i) {  // T_i = T_{i-1} origin_i Rot(axis_i, q_i), as rotation and translation
    p += R * arm.origin[i].topRightCorner<3, 1>();
    R = R * arm.origin[i].topLeftCorner<3, 3>() * rotation(arm, i, q(i));
    k.R[i] = R;
    k.p[i] = p;
    k.z[i] = R * arm.axis[i];
    k.I[i] = R * arm.inertia[i] * R.transpose();
  }
  k.pc = p + R * arm.tool.topRightCorner<3, 1>();
  k.Rc = R * arm.tool.topLeftCorner<3, 3>();
  return k;
}

// Pixel coordinates s (K) of the targets.
static VecK project(const Law& law, const Kinematics& k) {
  VecK s;
  for (int j = 0; j < P; ++j) {
    const Vec3 X = k.Rc.transpose() * (law.targets[j] - k.pc);
    s(2 * j) = law.u0 + law.fu * X(0) / X(2);
    s(2 * j + 1) = law.v0 + law.fv * X(1) / X(2);
  }
  return s;
}

// L_J = L(s, Z / depth_scale) Jc (K x N) and L_J' qd, Jc the camera Jacobian [v; w]
// in camera axes. The derivatives along qd: z_i' = w_i x z_i, p_i' = sum_{j<=i}
// z_j x (p_i - p_j) qd_j, and for a vector X held in camera axes,
// d(Rc^T X)/dt = Rc^T (X' - w_c x X).
static void task_jacobian(const Law& law, const Kinematics& k, const VecN& qd, MatKN& LJ, VecK& LJdot_qd) {
  Mat6N Jw;  // [v; w] in world axes
  std::array<Vec3, N> w, pdot;
  Vec3 wi = Vec3::Zero();
  for (int i = 0; i < N; ++i) {
    Jw.block<3, 1>(0, i) = k.z[i].cross(k.pc - k.p[i]);
    Jw.block<3, 1>(3, i) = k.z[i];
    Vec3 pd = Vec3::Zero();
    for (int j = 0; j < i; ++j) pd += k.z[j].cross(k.p[i] - k.p[j]) * qd(j);
    pdot[i] = pd;
    wi += k.z[i] * qd(i);
    w[i] = wi;
  }
  const Vec3 wc = w[N - 1];
  const Vec3 vc = Jw.topRows<3>() * qd;  // camera origin velocity (world)
  Vec3 Jv_dot_qd = Vec3::Zero(), Jw_dot_qd = Vec3::Zero();
  for (int i = 0; i < N; ++i) {
    const Vec3 zd = w[i].cross(k.z[i]);
    Jv_dot_qd += (zd.cross(k.pc - k.p[i]) + k.z[i].cross(vc - pdot[i])) * qd(i);
    Jw_dot_qd += zd * qd(i);
  }
  const Mat3 RcT = k.Rc.transpose();
  Mat6N Jc;
  Jc.topRows<3>() = RcT * Jw.topRows<3>();
  Jc.bottomRows<3>() = RcT * Jw.bottomRows<3>();
  Vec6 Jc_qd = Jc * qd, Jc_dot_qd;
  Jc_dot_qd.head<3>() = RcT * (Jv_dot_qd - wc.cross(vc));
  Jc_dot_qd.tail<3>() = RcT * (Jw_dot_qd - wc.cross(Jw.bottomRows<3>() * qd));
  for (int j = 0; j < P; ++j) {
    const Vec3 r = law.targets[j] - k.pc;
    const Vec3 X = RcT * r;
    const Vec3 Xd = -RcT * (vc + wc.cross(r));
    const double x = X(0) / X(2), y = X(1) / X(2), iz = 1.0 / (law.depth_scale * X(2));
    const double xd = (Xd(0) - x * Xd(2)) / X(2), yd = (Xd(1) - y * Xd(2)) / X(2);
    const double izd = -iz * Xd(2) / X(2);
    Eigen::Matrix<double, 2, 6> L, Ld;
    L << -iz, 0, x * iz, x * y, -(1 + x * x), y,
         0, -iz, y * iz, 1 + y * y, -x * y, -x;
    Ld << -izd, 0, xd * iz + x * izd, xd * y + x * yd, -2 * x * xd, yd,
          0, -izd, yd * iz + y * izd, 2 * y * yd, -(xd * y + x * yd), -xd;
    L.row(0) *= law.fu; Ld.row(0) *= law.fu;
    L.row(1) *= law.fv; Ld.row(1) *= law.fv;
    LJ.middleRows<2>(2 * j) = L * Jc;
    LJdot_qd.segment<2>(2 * j) = Ld * Jc_qd + L * Jc_dot_qd;
  }
}

// M(q) = diag(armature) + sum_i m_i Jc_i^T Jc_i + Jw_i^T I_i Jw_i (link i's COM Jacobian).
static MatN mass_matrix(const Arm& arm, const Kinematics& k) {
  MatN M = arm.armature.asDiagonal();
  for (int i = 0; i < N; ++i) {
    const Vec3 c = k.p[i] + k.R[i] * arm.com[i];
    const Mat3& I = k.I[i];
    Eigen::Matrix<double, 3, N> Jv = Eigen::Matrix<double, 3, N>::Zero(), Jr = Jv;
    for (int j = 0; j <= i; ++j) {
      Jv.col(j) = k.z[j].cross(c - k.p[j]);
      Jr.col(j) = k.z[j];
    }
    M.noalias() += arm.mass[i] * Jv.transpose() * Jv + Jr.transpose() * I * Jr;
  }
  return M;
}

// C(q, qd) qd + G(q): recursive Newton-Euler with qdd = 0, world axes.
static VecN bias(const Arm& arm, const Kinematics& k, const VecN& qd) {
  Vec3 w = Vec3::Zero(), wd = Vec3::Zero(), p_prev = Vec3::Zero(), acc = -arm.gravity;
  std::array<Vec3, N> f, n, c;
  for (int i = 0; i < N; ++i) {
    c[i] = k.R[i] * arm.com[i];
    const Mat3& I = k.I[i];
    const Vec3 r = k.p[i] - p_prev;
    acc += wd.cross(r) + w.cross(w.cross(r));
    wd += w.cross(k.z[i] * qd(i));
    w += k.z[i] * qd(i);
    p_prev = k.p[i];
    const Vec3 ac = acc + wd.cross(c[i]) + w.cross(w.cross(c[i]));
    f[i] = arm.mass[i] * ac;
    n[i] = I * wd + w.cross(I * w);
  }
  VecN tau;
  Vec3 F = Vec3::Zero(), Nm = Vec3::Zero();
  for (int i = N - 1; i >= 0; --i) {
    const Vec3 lever = i + 1 < N ? Vec3(k.p[i + 1] - k.p[i]) : Vec3::Zero();
    Nm = n[i] + c[i].cross(f[i]) + Nm + lever.cross(F);
    F = f[i] + F;
    tau(i) = k.z[i].dot(Nm);
  }
  return tau;
}

// R = M^(a/2) D^(-1/2), B = L_J M^-1 R and R^-1 qd. For M^-2 (a = 2) B = L_J D^(-1/2)
// and R^-1 qd = D^(1/2) M^-1 qd, for I (a = 0) R = D^(-1/2): no eigensolver.
static void weight_root(const Law& law, const MatN& M, const Eigen::LLT<MatN>& llt, const MatKN& LJ,
                        const VecN& qd, MatN& R, MatKN& B, VecN& Rinv_qd) {
  const VecN sD = law.D.cwiseSqrt();
  if (law.a == 2.0) {
    R = M * sD.cwiseInverse().asDiagonal();
    B = LJ * sD.cwiseInverse().asDiagonal();
    Rinv_qd = sD.cwiseProduct(llt.solve(qd));
  } else if (law.a == 0.0) {
    R = sD.cwiseInverse().asDiagonal();
    B = LJ * llt.solve(R);
    Rinv_qd = sD.cwiseProduct(qd);
  } else {
    Eigen::SelfAdjointEigenSolver<MatN> es(M);
    const VecN lam = es.eigenvalues();
    const MatN& V = es.eigenvectors();
    R = V * lam.array().pow(0.5 * law.a).matrix().asDiagonal() * V.transpose() * sD.cwiseInverse().asDiagonal();
    B = LJ * llt.solve(R);
    Rinv_qd = sD.cwiseProduct(V * lam.array().pow(-0.5 * law.a).matrix().asDiagonal() * (V.transpose() * qd));
  }
}

static VecN run_member(const Arm& arm, const Law& law, const Path& path, const Run& run, double* trace) {
  const int S = run.camera_latency + 2;  // frames kept: the one in use and the one before it
  std::vector<VecK> frames(S);
  const double frame_dt = run.camera_every * run.dt;
  auto slot = [S](long j) { return static_cast<int>(((j % S) + S) % S); };
  const int H = static_cast<int>(path.cos_coef.size());
  // s_d, s_d', s_d'' by the direct sum; cos(h th), sin(h th) by the angle-addition recurrence
  auto desired = [&](double t, int order) {
    const double th = path.omega * t + path.phase, c1 = std::cos(th), s1 = std::sin(th);
    double c = c1, s = s1;
    VecK out = order == 0 ? path.centre : VecK::Zero();
    for (int h = 1; h <= H; ++h) {
      const double hw = h * path.omega;
      if (order == 0) out += c * path.cos_coef[h - 1] + s * path.sin_coef[h - 1];
      else if (order == 1) out += hw * (-s * path.cos_coef[h - 1] + c * path.sin_coef[h - 1]);
      else out -= hw * hw * (c * path.cos_coef[h - 1] + s * path.sin_coef[h - 1]);
      const double cn = c * c1 - s * s1;
      s = s * c1 + c * s1;
      c = cn;
    }
    return out;
  };
  VecN q = run.q0, qd = run.qd0;
  {
    Law unit = law;
    unit.depth_scale = 1.0;
    const Kinematics k = kinematics(arm, q);
    MatKN L0;
    VecK unused;
    task_jacobian(unit, k, qd, L0, unused);
    const VecK s0 = project(law, k), ds = frame_dt * (L0 * qd);
    for (int j = -(run.camera_latency + 1); j < 0; ++j) frames[slot(j)] = s0 + j * ds;
  }
  if (trace) std::memcpy(trace, q.data(), sizeof(double) * N);
  long frame_in_use = -(1L << 40);
  VecK sd, sd_dot, e, e_dot;
  for (long step = 0; step < run.steps; ++step) {
    const Kinematics k = kinematics(arm, q);
    if (step % run.camera_every == 0) frames[slot(step / run.camera_every)] = project(law, k);
    const long j = step / run.camera_every - run.camera_latency;
    if (j != frame_in_use) {  // the reference at the image's time changes once per frame
      frame_in_use = j;
      const double t_seen = j * frame_dt;
      const VecK& s = frames[slot(j)];
      sd = desired(t_seen, 0);
      sd_dot = desired(t_seen - 0.5 * frame_dt, 1);
      e = sd - s;
      e_dot = sd_dot - (s - frames[slot(j - 1)]) / frame_dt;
    }
    const VecK sdd = desired(step * run.dt, 2);
    const MatN M = mass_matrix(arm, k);
    const VecN h = bias(arm, k, qd);
    const Eigen::LLT<MatN> llt(M);
    MatKN LJ;
    VecK LJdot_qd;
    task_jacobian(law, k, qd, LJ, LJdot_qd);
    const VecK b = sdd + law.K_D.cwiseProduct(e_dot) + law.K_P.cwiseProduct(e) - LJdot_qd;
    // tau = R B^+ b + h - k_Dr R (I - B^+ B) R^-1 qd, applied to vectors
    MatN R;
    MatKN B;
    VecN Rinv_qd;
    weight_root(law, M, llt, LJ, qd, R, B, Rinv_qd);
    const MatNK Bp = B.transpose() * (B * B.transpose()).inverse();  // B has full row rank
    const VecN null_qd = Rinv_qd - Bp * (B * Rinv_qd);
    VecN tau = R * (Bp * b - law.k_Dr * null_qd) + h;
    tau = tau.cwiseMax(-law.tau_max).cwiseMin(law.tau_max);
    qd += run.dt * llt.solve(tau - h);  // semi-implicit Euler
    q += run.dt * qd;
    if (trace) std::memcpy(trace + (step + 1) * N, q.data(), sizeof(double) * N);
  }
  return q;
}

// ---------------------------------------------------------------------------
// Input, threads, timing.

struct Reader {
  std::ifstream in;
  explicit Reader(const char* path) : in(path) {
    if (!in) { std::fprintf(stderr, "dvs_loop: cannot read %s\n", path); std::exit(2); }
  }
  double next() {
    double x;
    if (!(in >> x)) { std::fprintf(stderr, "dvs_loop: input ended early\n"); std::exit(2); }
    return x;
  }
  template <class M> void fill(M& m) {  // row-major, as numpy writes
    for (int r = 0; r < m.rows(); ++r) for (int c = 0; c < m.cols(); ++c) m(r, c) = next();
  }
};

int main(int argc, char** argv) {
  if (argc < 2) { std::fprintf(stderr, "usage: dvs_loop INPUT --members B --threads T --repeats R [--trace FILE]\n"); return 2; }
  long members = 1;
  int threads = 1, repeats = 3;
  const char* trace_path = nullptr;
  for (int i = 2; i + 1 < argc; i += 2) {
    const std::string key = argv[i];
    if (key == "--members") members = std::atol(argv[i + 1]);
    else if (key == "--threads") threads = std::atoi(argv[i + 1]);
    else if (key == "--repeats") repeats = std::atoi(argv[i + 1]);
    else if (key == "--trace") trace_path = argv[i + 1];
    else { std::fprintf(stderr, "dvs_loop: unknown option %s\n", key.c_str()); return 2; }
  }
  Reader rd(argv[1]);
  if (rd.next() != N || rd.next() != P) { std::fprintf(stderr, "dvs_loop: built for N=%d P=%d\n", N, P); return 2; }
  const int H = static_cast<int>(rd.next());
  Arm arm;
  Law law;
  Path path;
  Run run;
  for (int i = 0; i < N; ++i) rd.fill(arm.origin[i]);
  for (int i = 0; i < N; ++i) {
    rd.fill(arm.axis[i]);
    const Vec3& a = arm.axis[i];
    arm.K1[i] << 0, -a(2), a(1), a(2), 0, -a(0), -a(1), a(0), 0;
    arm.K2[i] = arm.K1[i] * arm.K1[i];
  }
  for (int i = 0; i < N; ++i) arm.mass[i] = rd.next();
  for (int i = 0; i < N; ++i) rd.fill(arm.com[i]);
  for (int i = 0; i < N; ++i) rd.fill(arm.inertia[i]);
  rd.fill(arm.armature);
  rd.fill(arm.gravity);
  rd.fill(arm.tool);
  law.fu = rd.next(); law.fv = rd.next(); law.u0 = rd.next(); law.v0 = rd.next();
  law.a = rd.next();
  rd.fill(law.D);
  rd.fill(law.K_P);
  rd.fill(law.K_D);
  law.k_Dr = rd.next();
  law.depth_scale = rd.next();
  rd.fill(law.tau_max);
  for (int j = 0; j < P; ++j) rd.fill(law.targets[j]);
  rd.fill(path.centre);
  path.cos_coef.resize(H);
  path.sin_coef.resize(H);
  for (int h = 0; h < H; ++h) rd.fill(path.cos_coef[h]);
  for (int h = 0; h < H; ++h) rd.fill(path.sin_coef[h]);
  path.omega = rd.next(); path.phase = rd.next();
  rd.fill(run.q0);
  rd.fill(run.qd0);
  run.dt = rd.next();
  run.steps = static_cast<long>(rd.next());
  run.camera_every = static_cast<int>(rd.next());
  run.camera_latency = static_cast<int>(rd.next());

  if (trace_path) {
    std::vector<double> trace((run.steps + 1) * N);
    run_member(arm, law, path, run, trace.data());
    std::ofstream out(trace_path, std::ios::binary);
    out.write(reinterpret_cast<const char*>(trace.data()), sizeof(double) * trace.size());
  }
  std::vector<VecN> final_q(members);
  double best = 1e300;
  for (int r = 0; r < repeats; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t)
      pool.emplace_back([&, t] {
        for (long m = t; m < members; m += threads) final_q[m] = run_member(arm, law, path, run, nullptr);
      });
    for (auto& th : pool) th.join();
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    best = s < best ? s : best;
  }
  double checksum = 0;  // the members' results are used, so no loop is optimised away
  for (const auto& q : final_q) checksum += q.sum();
  std::printf("{\"members\": %ld, \"threads\": %d, \"repeats\": %d, \"steps\": %ld, \"best_s\": %.9g, "
              "\"steps_per_s\": %.9g, \"checksum\": %.17g}\n",
              members, threads, repeats, run.steps, best, members * run.steps / best, checksum);
  return 0;
}
