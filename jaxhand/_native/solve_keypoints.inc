// solve_keypoints on SIMD lanes (included by fingertip_poses.cc in its variant role, after
// the lane helpers and the chains): jaxhand/_ik_points.py's closed-form keypoint seed,
// _lm.solve_arrow on _ik_points._problem (the wrist pose shared, one block per finger, the
// Schur complement on the wrist's 6 parameters), and the per-frame result (residuals, their
// median, the sanity checks, the result code), operation for operation. The one deviation
// is the seed's rigid fit: the optimal rotation as Horn's quaternion (the top eigenvector of
// a 4 x 4 symmetric matrix, by Jacobi sweeps) instead of the SVD of the Kabsch fit: the
// same maximiser of trace(R H) over rotations, without a per-frame LAPACK call.

using KeypointSettings = JaxhandKeypointSettingsT<Real>;

constexpr int kPoints = 21;                        // KEYPOINT_NAMES
constexpr int kKpFirst[5] = {2, 5, 9, 13, 17};     // each finger's first keypoint
constexpr int kKpCount[5] = {3, 4, 4, 4, 4};       // and its keypoints
constexpr int kKpFrame[5][4] = {{1, 2, 3, 0}, {0, 2, 3, 4}, {0, 2, 3, 4}, {0, 2, 3, 4}, {0, 2, 3, 4}};  // DH frames
constexpr int kPalm[6] = {0, 1, 5, 9, 13, 17};     // _ik_points.PALM_POINTS

// A frame's data over kL hands: the points where present (else zero), their weights where
// present (else zero), the prior.
struct KeypointData {
  V y[kPoints][3];
  V w[kPoints];
  V prior[kJ];
};

// Finger F's keypoints P (the wrist frame) at its angles x (_markers._finger_point_columns
// on KEYPOINT_LAYOUT's frames) and, with Velocities, each point's velocity dP[i][j] under
// joint j (_markers._joint_velocities: z_j x (P - o_j), mirrored, rotated by the base; set
// for the joints up to the point's frame only).
template <int F, bool Velocities>
__attribute__((always_inline)) inline void finger_keypoints(const V (&x)[5], const Geometry& g, V (&P)[4][3],
                                                            V (&dP)[4][5][3]) {
  constexpr int n = kCount[F], np = kKpCount[F];
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  V e[5], s[5], c[5];
  for (int i = 0; i < n; ++i) e[i] = x[i];
  for (int i = (F == 0 ? 2 : 3); i < n; ++i) e[i] = e[i - 1] + e[i];  // effective angles
  for (int i = 0; i < n; ++i) sincos_lanes(e[i], s[i], c[i]);
  V o[5][3];  // the origins of the finger's DH frames, chain coordinates
  if constexpr (F == 0) {
    const Real* L = g.thumb;
    o[0][0] = zero; o[0][1] = zero; o[0][2] = zero;
    V px = zero, py = zero;
    for (int k = 1; k < 4; ++k) {
      px = px + L[k - 1] * c[k];
      py = py + L[k - 1] * s[k];
      o[k][0] = c[0] * px; o[k][1] = s[0] * px; o[k][2] = py;
    }
  } else {
    const Real* L = g.fingers[F - 1];
    o[0][0] = c[0] * L[0]; o[0][1] = s[0] * L[0]; o[0][2] = zero;
    for (int a = 0; a < 3; ++a) o[1][a] = o[0][a];
    V px = zero, py = zero;
    for (int k = 2; k < 5; ++k) {
      px = px + L[k - 1] * c[k];
      py = py + L[k - 1] * s[k];
      const V m0 = L[0] + c[1] * px, m1 = py, m2 = s[1] * px;
      o[k][0] = c[0] * m0 - s[0] * m1; o[k][1] = s[0] * m0 + c[0] * m1; o[k][2] = m2;
    }
  }
  const Real(*B)[4] = g.bases[F];
  for (int i = 0; i < np; ++i) {
    const int fr = kKpFrame[F][i];
    const V pz = g.left ? zero - o[fr][2] : o[fr][2];
    for (int r = 0; r < 3; ++r) P[i][r] = B[r][3] + B[r][0] * o[fr][0] + B[r][1] * o[fr][1] + B[r][2] * pz;
  }
  if constexpr (Velocities) {
    V ax[5][3];  // joint j's axis: the z axis of frame j - 1 (the base's for j = 0)
    ax[0][0] = zero; ax[0][1] = zero; ax[0][2] = one;
    for (int j = 1; j < n; ++j) {
      if (F == 0 || j == 1) {
        ax[j][0] = s[0]; ax[j][1] = zero - c[0]; ax[j][2] = zero;
      } else {
        ax[j][0] = zero - c[0] * s[1]; ax[j][1] = zero - s[0] * s[1]; ax[j][2] = c[1];
      }
    }
    for (int i = 0; i < np; ++i) {
      const int fr = kKpFrame[F][i];
      for (int j = 0; j <= fr; ++j) {
        V d[3];
        for (int a = 0; a < 3; ++a) d[a] = j == 0 ? o[fr][a] : o[fr][a] - o[j - 1][a];
        V v[3] = {ax[j][1] * d[2] - ax[j][2] * d[1], ax[j][2] * d[0] - ax[j][0] * d[2],
                  ax[j][0] * d[1] - ax[j][1] * d[0]};
        if (g.left) v[2] = zero - v[2];
        for (int r = 0; r < 3; ++r) dP[i][j][r] = B[r][0] * v[0] + B[r][1] * v[1] + B[r][2] * v[2];
      }
    }
  }
}

// _ik_points._Sums over kL hands: W = sum w, m = sum w P, M = sum w (|P|^2 I - P P^T) (upper
// triangle, row-major), g_rot = sum w P x e, g_t = sum w e, cost = half sum w |e|^2.
struct PointSums {
  V W, m[3], M[6], g_rot[3], g_t[3], cost;
};

inline void zero_sums(PointSums& S) {
  const V zero = V{} + 0.0_r;
  S.W = zero; S.cost = zero;
  for (int a = 0; a < 3; ++a) { S.m[a] = zero; S.g_rot[a] = zero; S.g_t[a] = zero; }
  for (int a = 0; a < 6; ++a) S.M[a] = zero;
}

__attribute__((always_inline)) inline void add_point(PointSums& S, const V (&P)[3], const V (&e)[3], V w) {
  S.W = S.W + w;
  const V pp = P[0] * P[0] + P[1] * P[1] + P[2] * P[2];
  int k = 0;
  for (int a = 0; a < 3; ++a) {
    S.m[a] = S.m[a] + w * P[a];
    S.g_t[a] = S.g_t[a] + w * e[a];
    for (int b = a; b < 3; ++b, ++k) S.M[k] = S.M[k] + w * ((a == b ? pp : V{} + 0.0_r) - P[a] * P[b]);
  }
  S.g_rot[0] = S.g_rot[0] + w * (P[1] * e[2] - P[2] * e[1]);
  S.g_rot[1] = S.g_rot[1] + w * (P[2] * e[0] - P[0] * e[2]);
  S.g_rot[2] = S.g_rot[2] + w * (P[0] * e[1] - P[1] * e[0]);
  S.cost = S.cost + 0.5_r * w * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
}

// A point y in the wrist frame of the pose s (R's rows, then t): R^T (y - t)
__attribute__((always_inline)) inline void to_wrist(const V (&s)[12], const V (&y)[3], V (&out)[3]) {
  const V d0 = y[0] - s[9], d1 = y[1] - s[10], d2 = y[2] - s[11];
  for (int c = 0; c < 3; ++c) out[c] = s[c] * d0 + s[3 + c] * d1 + s[6 + c] * d2;
}

// The arrow's parts (_lm.ArrowProblem.normal_equations) over kL hands.
struct KeypointArrow {
  V gs[6], A[6][6];
  V g[kJ];          // the blocks' gradients, JOINT_NAMES order
  V D[5][5][5];     // each finger's J^T J (with the prior)
  V Bm[5][6][5];    // each finger's shared x block part
};

// Finger F's share of the cost (its points and its prior) at (s, x), into sums; with
// Derivatives its gradient, D and B parts into out.
template <int F, bool Derivatives>
__attribute__((always_inline)) inline void keypoint_block(const KeypointData& d, const V (&s)[12], const V (&x)[kJ],
                                                          const Geometry& g, Real pw2, PointSums& sums,
                                                          KeypointArrow* out) {
  constexpr int o = kFirst[F], n = kCount[F], np = kKpCount[F];
  const V zero = V{} + 0.0_r;
  V xf[5], P[4][3], dP[4][5][3];
  for (int i = 0; i < n; ++i) xf[i] = x[o + i];
  finger_keypoints<F, Derivatives>(xf, g, P, dP);
  V e[4][3];
  PointSums own;
  zero_sums(own);
  for (int i = 0; i < np; ++i) {
    V yw[3];
    to_wrist(s, d.y[kKpFirst[F] + i], yw);
    for (int a = 0; a < 3; ++a) e[i][a] = P[i][a] - yw[a];
    add_point(own, P[i], e[i], d.w[kKpFirst[F] + i]);
  }
  V dx[5], prior_cost = zero;
  for (int i = 0; i < n; ++i) {
    dx[i] = xf[i] - d.prior[o + i];
    prior_cost = prior_cost + dx[i] * dx[i];
  }
  own.cost = own.cost + 0.5_r * pw2 * prior_cost;
  sums.W = sums.W + own.W;
  sums.cost = sums.cost + own.cost;
  for (int a = 0; a < 3; ++a) {
    sums.m[a] = sums.m[a] + own.m[a];
    sums.g_rot[a] = sums.g_rot[a] + own.g_rot[a];
    sums.g_t[a] = sums.g_t[a] + own.g_t[a];
  }
  for (int a = 0; a < 6; ++a) sums.M[a] = sums.M[a] + own.M[a];
  if constexpr (Derivatives) {
    for (int j = 0; j < n; ++j) {
      V gj = zero, brot[3] = {zero, zero, zero}, bt[3] = {zero, zero, zero};
      for (int i = 0; i < np; ++i) {
        if (j > kKpFrame[F][i]) continue;
        const V* v = dP[i][j];
        const V w = d.w[kKpFirst[F] + i];
        gj = gj + w * (v[0] * e[i][0] + v[1] * e[i][1] + v[2] * e[i][2]);
        brot[0] = brot[0] + w * (P[i][1] * v[2] - P[i][2] * v[1]);
        brot[1] = brot[1] + w * (P[i][2] * v[0] - P[i][0] * v[2]);
        brot[2] = brot[2] + w * (P[i][0] * v[1] - P[i][1] * v[0]);
        for (int a = 0; a < 3; ++a) bt[a] = bt[a] + w * v[a];
      }
      out->g[o + j] = gj + pw2 * dx[j];
      for (int k = j; k < n; ++k) {
        V acc = zero;
        for (int i = 0; i < np; ++i) {
          if (j > kKpFrame[F][i] || k > kKpFrame[F][i]) continue;
          const V* u = dP[i][j];
          const V* v = dP[i][k];
          acc = acc + d.w[kKpFirst[F] + i] * (u[0] * v[0] + u[1] * v[1] + u[2] * v[2]);
        }
        out->D[F][j][k] = acc + (j == k ? pw2 : 0.0_r);
        out->D[F][k][j] = out->D[F][j][k];
      }
      for (int r = 0; r < 3; ++r) {  // R (sum w P x dP), R (sum w dP)
        out->Bm[F][r][j] = s[3 * r] * brot[0] + s[3 * r + 1] * brot[1] + s[3 * r + 2] * brot[2];
        out->Bm[F][3 + r][j] = s[3 * r] * bt[0] + s[3 * r + 1] * bt[1] + s[3 * r + 2] * bt[2];
      }
    }
  }
}

// The points fixed in the wrist frame (the wrist, the thumb's base): their sums
__attribute__((always_inline)) inline void keypoint_palm_sums(const KeypointData& d, const V (&s)[12],
                                                              const Geometry& g, PointSums& sums) {
  const V zero = V{} + 0.0_r;
  for (int i = 0; i < 2; ++i) {
    V P[3], yw[3], e[3];
    for (int a = 0; a < 3; ++a) P[a] = i == 0 ? zero : zero + g.bases[0][a][3];
    to_wrist(s, d.y[i], yw);
    for (int a = 0; a < 3; ++a) e[a] = P[a] - yw[a];
    add_point(sums, P, e, d.w[i]);
  }
}

// _problem's shared_rows: the wrist pose's rows of the arrow (gs, A) from the sums over
// every point, rotated by the pose s (R's rows, then t)
__attribute__((always_inline)) inline void shared_rows(const PointSums& sums, const V (&s)[12], KeypointArrow* out) {
  const V zero = V{} + 0.0_r;
  auto Rv = [&](const V (&v)[3], int a) { return s[3 * a] * v[0] + s[3 * a + 1] * v[1] + s[3 * a + 2] * v[2]; };
  for (int a = 0; a < 3; ++a) {
    out->gs[a] = Rv(sums.g_rot, a);
    out->gs[3 + a] = Rv(sums.g_t, a);
  }
  const V Mf[3][3] = {{sums.M[0], sums.M[1], sums.M[2]}, {sums.M[1], sums.M[3], sums.M[4]},
                      {sums.M[2], sums.M[4], sums.M[5]}};
  V RM[3][3];
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) RM[a][b] = s[3 * a] * Mf[0][b] + s[3 * a + 1] * Mf[1][b] + s[3 * a + 2] * Mf[2][b];
  V c[3];
  for (int a = 0; a < 3; ++a) c[a] = Rv(sums.m, a);
  const V Art[3][3] = {{zero, zero - c[2], c[1]}, {c[2], zero, zero - c[0]}, {zero - c[1], c[0], zero}};  // [R m]x
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) {
      out->A[a][b] = RM[a][0] * s[3 * b] + RM[a][1] * s[3 * b + 1] + RM[a][2] * s[3 * b + 2];  // R M R^T
      out->A[a][3 + b] = Art[a][b];
      out->A[3 + a][b] = Art[b][a];
      out->A[3 + a][3 + b] = a == b ? sums.W : zero;
    }
}

// Half the weighted sum of squares at (s, x); with Derivatives, the arrow's parts into out
template <bool Derivatives>
inline V keypoint_system(const KeypointData& d, const V (&s)[12], const V (&x)[kJ], const Geometry& g, Real pw2,
                         KeypointArrow* out) {
  PointSums sums;
  zero_sums(sums);
  keypoint_palm_sums(d, s, g, sums);
  keypoint_block<0, Derivatives>(d, s, x, g, pw2, sums, out);
  keypoint_block<1, Derivatives>(d, s, x, g, pw2, sums, out);
  keypoint_block<2, Derivatives>(d, s, x, g, pw2, sums, out);
  keypoint_block<3, Derivatives>(d, s, x, g, pw2, sums, out);
  keypoint_block<4, Derivatives>(d, s, x, g, pw2, sums, out);
  if constexpr (Derivatives) shared_rows(sums, s, out);
  return sums.cost;
}

// The pose s moved by ds (_ik_points._retract): cayley(ds[:3]) R, t + ds[3:]
__attribute__((always_inline)) inline void retract_lanes(const V (&s)[12], const V (&ds)[6], V (&out)[12]) {
  const V zero = V{} + 0.0_r;
  const V a[3] = {0.5_r * ds[0], 0.5_r * ds[1], 0.5_r * ds[2]};
  const V K[3][3] = {{zero, zero - a[2], a[1]}, {a[2], zero, zero - a[0]}, {zero - a[1], a[0], zero}};
  const V scale = 2.0_r / (1.0_r + (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]));
  V C[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const V KK = K[i][0] * K[0][j] + K[i][1] * K[1][j] + K[i][2] * K[2][j];
      C[i][j] = (i == j ? 1.0_r : 0.0_r) + scale * (K[i][j] + KK);
    }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) out[3 * i + j] = C[i][0] * s[j] + C[i][1] * s[3 + j] + C[i][2] * s[6 + j];
  for (int a = 0; a < 3; ++a) out[9 + a] = s[9 + a] + ds[3 + a];
}

// Finger F's part of the damped Schur step (_lm._step): its damped, frozen-aware D
// solved against [Bf^T, g f] (Y: 6 x n, y: n), S and rhs reduced by it.
template <int F>
__attribute__((always_inline)) inline void schur_block(const KeypointArrow& ar, const V (&free_)[kJ], V mu, Real eps,
                                                       V (&S)[6][6], V (&rhs)[6], V (&Y)[6][5], V (&y)[5]) {
  constexpr int o = kFirst[F], n = kCount[F];
  const V one = V{} + 1.0_r;
  V Dd[6][6], L[6][6];
  for (int i = 0; i < n; ++i) {
    for (int j = 0; j < i; ++j) Dd[i][j] = ar.D[F][i][j] * free_[o + i] * free_[o + j];
    const V di = ar.D[F][i][i];
    Dd[i][i] = di * free_[o + i] * free_[o + i] + (free_[o + i] * mu * (di + eps) + (one - free_[o + i]));
  }
  cholesky_lanes<n>(Dd, L);
  V Bf[6][5];
  for (int r = 0; r < 6; ++r) {
    V b[6], sol[6];
    for (int i = 0; i < n; ++i) b[i] = Bf[r][i] = ar.Bm[F][r][i] * free_[o + i];
    cholesky_solve_lanes<n>(L, b, sol);
    for (int i = 0; i < n; ++i) Y[r][i] = sol[i];
  }
  {
    V b[6], sol[6];
    for (int i = 0; i < n; ++i) b[i] = ar.g[o + i] * free_[o + i];
    cholesky_solve_lanes<n>(L, b, sol);
    for (int i = 0; i < n; ++i) y[i] = sol[i];
  }
  for (int i = 0; i < 6; ++i) {
    for (int j = 0; j <= i; ++j) {
      V acc = Bf[i][0] * Y[j][0];
      for (int m = 1; m < n; ++m) acc = acc + Bf[i][m] * Y[j][m];
      S[i][j] = S[i][j] - acc;
    }
    V acc = Bf[i][0] * y[0];
    for (int m = 1; m < n; ++m) acc = acc + Bf[i][m] * y[m];
    rhs[i] = rhs[i] - acc;
  }
}

template <int F>
__attribute__((always_inline)) inline void block_update(const V (&Y)[6][5], const V (&y)[5], const V (&ds)[6],
                                                        const V (&free_)[kJ], V (&dx)[kJ]) {
  constexpr int o = kFirst[F], n = kCount[F];
  for (int i = 0; i < n; ++i) {
    V acc = y[i];
    for (int r = 0; r < 6; ++r) acc = acc + Y[r][i] * ds[r];
    dx[o + i] = (V{} + 0.0_r - acc) * free_[o + i];
  }
}

// The keypoints of kL hands at (s, x) in the data's frame (R P + t), (21 x 3)
inline void keypoint_model(const V (&s)[12], const V (&x)[kJ], const Geometry& g, V (&out)[kPoints][3]) {
  const V zero = V{} + 0.0_r;
  V P[kPoints][3];
  for (int a = 0; a < 3; ++a) { P[0][a] = zero; P[1][a] = zero + g.bases[0][a][3]; }
  auto finger = [&](auto F_) {
    constexpr int F = decltype(F_)::value;
    V xf[5], Pf[4][3], dP[4][5][3];
    for (int i = 0; i < kCount[F]; ++i) xf[i] = x[kFirst[F] + i];
    finger_keypoints<F, false>(xf, g, Pf, dP);
    for (int i = 0; i < kKpCount[F]; ++i)
      for (int a = 0; a < 3; ++a) P[kKpFirst[F] + i][a] = Pf[i][a];
  };
  finger(std::integral_constant<int, 0>{});
  finger(std::integral_constant<int, 1>{});
  finger(std::integral_constant<int, 2>{});
  finger(std::integral_constant<int, 3>{});
  finger(std::integral_constant<int, 4>{});
  for (int i = 0; i < kPoints; ++i)
    for (int a = 0; a < 3; ++a)
      out[i][a] = s[9 + a] + s[3 * a] * P[i][0] + s[3 * a + 1] * P[i][1] + s[3 * a + 2] * P[i][2];
}

// The rotation maximising trace(R H) (Horn: the top eigenvector of his 4 x 4 matrix N(H),
// a unit quaternion), by cyclic Jacobi sweeps on N; as _ik_points._kabsch's rotation.
inline void horn_rotation(const V (&H)[3][3], V (&R)[3][3]) {
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  const V xx = H[0][0], xy = H[0][1], xz = H[0][2], yx = H[1][0], yy = H[1][1], yz = H[1][2], zx = H[2][0],
          zy = H[2][1], zz = H[2][2];
  V N[4][4] = {{xx + yy + zz, yz - zy, zx - xz, xy - yx},
               {yz - zy, xx - yy - zz, xy + yx, zx + xz},
               {zx - xz, xy + yx, yy - xx - zz, yz + zy},
               {xy - yx, zx + xz, yz + zy, zz - xx - yy}};
  V E[4][4];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) E[i][j] = i == j ? one : zero;
  for (int sweep = 0; sweep < 6; ++sweep)
    for (int p = 0; p < 3; ++p)
      for (int q = p + 1; q < 4; ++q) {
        const V apq = N[p][q];
        const VI skip = vabs(apq) <= splat(1e-30_r);
        const V theta = (N[q][q] - N[p][p]) / (2.0_r * vsel(skip, one, apq));
        const V sg = vsel(theta < zero, zero - 1.0_r, one);
        V t = sg / (vabs(theta) + vsqrt(theta * theta + 1.0_r));
        t = vsel(skip | (theta != theta), zero, t);
        const V c = 1.0_r / vsqrt(t * t + 1.0_r), sn = t * c;
        for (int k = 0; k < 4; ++k) {  // N J
          const V kp = N[k][p], kq = N[k][q];
          N[k][p] = c * kp - sn * kq;
          N[k][q] = sn * kp + c * kq;
        }
        for (int k = 0; k < 4; ++k) {  // J^T (N J)
          const V pk = N[p][k], qk = N[q][k];
          N[p][k] = c * pk - sn * qk;
          N[q][k] = sn * pk + c * qk;
        }
        for (int k = 0; k < 4; ++k) {
          const V kp = E[k][p], kq = E[k][q];
          E[k][p] = c * kp - sn * kq;
          E[k][q] = sn * kp + c * kq;
        }
      }
  V best = N[0][0], qv[4] = {E[0][0], E[1][0], E[2][0], E[3][0]};
  for (int k = 1; k < 4; ++k) {
    const VI better = N[k][k] > best;
    best = vsel(better, N[k][k], best);
    for (int i = 0; i < 4; ++i) qv[i] = vsel(better, E[i][k], qv[i]);
  }
  const V w = qv[0], x = qv[1], y = qv[2], z = qv[3];
  const V nn = 1.0_r / (w * w + x * x + y * y + z * z);
  R[0][0] = (w * w + x * x - y * y - z * z) * nn; R[0][1] = 2.0_r * (x * y - w * z) * nn;
  R[0][2] = 2.0_r * (x * z + w * y) * nn;
  R[1][0] = 2.0_r * (x * y + w * z) * nn; R[1][1] = (w * w - x * x + y * y - z * z) * nn;
  R[1][2] = 2.0_r * (y * z - w * x) * nn;
  R[2][0] = 2.0_r * (x * z - w * y) * nn; R[2][1] = 2.0_r * (y * z + w * x) * nn;
  R[2][2] = (w * w - x * x - y * y + z * z) * nn;
}

// _ik_points._wrist_fit over kL frames: the pose s (R's rows, then t) of the weighted rigid
// fit y ~ R rest + t of the points `fixed` in the wrist frame where 3 or more of them are
// present, else of all points (Horn's rotation, as _kabsch's)
template <int m>
inline void wrist_fit_lanes(const V (&rest)[m][3], const V (&y)[m][3], const V (&w)[m], const bool (&fixed)[m],
                            V (&s)[12]) {
  const V zero = V{} + 0.0_r;
  VI count = VI{};
  for (int i = 0; i < m; ++i)
    if (fixed[i]) count -= w[i] > zero;
  const VI enough = count >= 3;
  V wk[m];
  for (int i = 0; i < m; ++i) wk[i] = fixed[i] ? w[i] : vsel(enough, zero, w[i]);
  V wsum = zero, mc[3] = {zero, zero, zero}, yc[3] = {zero, zero, zero};
  for (int i = 0; i < m; ++i) wsum = wsum + wk[i];
  wsum = vmax(wsum, V{} + 1e-30_r);
  for (int i = 0; i < m; ++i)
    for (int a = 0; a < 3; ++a) {
      mc[a] = mc[a] + wk[i] * rest[i][a];
      yc[a] = yc[a] + wk[i] * y[i][a];
    }
  for (int a = 0; a < 3; ++a) { mc[a] = mc[a] / wsum; yc[a] = yc[a] / wsum; }
  V H[3][3];
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) {
      V acc = zero;
      for (int i = 0; i < m; ++i) acc = acc + (rest[i][a] - mc[a]) * wk[i] * (y[i][b] - yc[b]);
      H[a][b] = acc;
    }
  V R[3][3];
  horn_rotation(H, R);
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) s[3 * a + b] = R[a][b];
    s[9 + a] = yc[a] - (R[a][0] * mc[0] + R[a][1] * mc[1] + R[a][2] * mc[2]);
  }
}

// _ik_points._segment_joint_angles of a planar 3-link chain: link ends (u, v) -> the first
// segment's absolute angle, then each segment's angle relative to the one before
__attribute__((always_inline)) inline void segment_angles(const V (&u)[3], const V (&v)[3], V (&out)[3]) {
  V absolute[3];
  for (int k = 0; k < 3; ++k)
    absolute[k] = k == 0 ? atan2_lanes(v[0], u[0]) : atan2_lanes(v[k] - v[k - 1], u[k] - u[k - 1]);
  out[0] = absolute[0];
  out[1] = wrap_lanes(absolute[1] - absolute[0]);
  out[2] = wrap_lanes(absolute[2] - absolute[1]);
}

// _ik_points._seed over kL hands: the wrist pose (s) from a weighted rigid fit of the palm
// points against the hand at the prior, then each finger's angles from its points (x)
inline void keypoint_seed(const KeypointData& d, const Geometry& g, const KeypointSettings& S, V (&s)[12],
                          V (&x)[kJ]) {
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  V rest[kPoints][3];
  {
    V eye[12] = {one, zero, zero, zero, one, zero, zero, zero, one, zero, zero, zero};
    keypoint_model(eye, d.prior, g, rest);
  }
  bool palm[kPoints] = {};
  for (int k : kPalm) palm[k] = true;
  wrist_fit_lanes<kPoints>(rest, d.y, d.w, palm, s);
  for (int j = 0; j < kJ; ++j) x[j] = d.prior[j];
  for (int f = 0; f < 5; ++f) {
    const Real(*B)[4] = g.bases[f];
    const int np = kKpCount[f], first = kKpFirst[f];
    V pb[4][3];
    VI full = (VI{} - 1);
    for (int i = 0; i < np; ++i) {
      V pw[3];
      to_wrist(s, d.y[first + i], pw);
      const V dv[3] = {pw[0] - B[0][3], pw[1] - B[1][3], pw[2] - B[2][3]};
      for (int c = 0; c < 3; ++c) pb[i][c] = B[0][c] * dv[0] + B[1][c] * dv[1] + B[2][c] * dv[2];  // B^T (p - b)
      if (g.left) pb[i][2] = zero - pb[i][2];
      full &= d.w[first + i] > zero;
    }
    V ang[5];
    if (f == 0) {
      const V t1 = atan2_lanes(pb[2][1], pb[2][0]);
      V s1, c1;
      sincos_lanes(t1, s1, c1);
      V u[3], v[3], seg[3];
      for (int k = 0; k < 3; ++k) { u[k] = c1 * pb[k][0] + s1 * pb[k][1]; v[k] = pb[k][2]; }
      segment_angles(u, v, seg);
      ang[0] = t1; ang[1] = seg[0]; ang[2] = seg[1]; ang[3] = seg[2];
    } else {
      const V t1 = atan2_lanes(pb[0][1], pb[0][0]);
      V s1, c1;
      sincos_lanes(t1, s1, c1);
      V rel[3][3], tot[3] = {zero, zero, zero};
      for (int k = 0; k < 3; ++k) {
        const V rx = pb[k + 1][0] - pb[0][0], ry = pb[k + 1][1] - pb[0][1], rz = pb[k + 1][2] - pb[0][2];
        rel[k][0] = c1 * rx + s1 * ry; rel[k][1] = zero - s1 * rx + c1 * ry; rel[k][2] = rz;
        for (int a = 0; a < 3; ++a) tot[a] = tot[a] + rel[k][a];
      }
      const V sg = vsel(tot[0] < zero, zero - 1.0_r, one);  // the principal branch of the abduction
      const V t2 = atan2_lanes(sg * tot[2], sg * tot[0]);
      V s2, c2;
      sincos_lanes(t2, s2, c2);
      V u[3], v[3], seg[3];
      for (int k = 0; k < 3; ++k) { u[k] = c2 * rel[k][0] + s2 * rel[k][2]; v[k] = rel[k][1]; }
      segment_angles(u, v, seg);
      ang[0] = t1; ang[1] = t2; ang[2] = seg[0]; ang[3] = seg[1]; ang[4] = seg[2];
    }
    for (int j = 0; j < kCount[f]; ++j) x[kFirst[f] + j] = vsel(full, ang[j], d.prior[kFirst[f] + j]);
  }
  for (int j = 0; j < kJ; ++j) x[j] = vclip(x[j], splat(S.lower[j]), splat(S.upper[j]));
}

// _lm.solve_arrow over kL frames (its tolerances for the lanes' dtype, DAMPING) from (s, x), in place:
// system(std::true_type or std::false_type, s, x, out) is the problem's half sum of
// squares at (s, x), with true_type also its arrow's parts into *out. Returns the cost at
// the answer, which frames converged (ok) and their accepted steps (n_acc).
template <class System>
__attribute__((always_inline)) inline void arrow_lm(const System& system, const KeypointSettings& S, V (&s)[12],
                                                    V (&x)[kJ], V& cost, VI& ok, VI& n_acc) {
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  constexpr bool f64 = sizeof(Real) == 8;  // solve_arrow's defaults: ftol, gtol, and Damping's eps
  const Real ftol = f64 ? 1e-9_r : 1e-5_r, gtol = f64 ? 1e-7_r : 1e-4_r, eps = f64 ? 1e-12_r : 1e-7_r;
  cost = system(std::false_type{}, s, x, nullptr);
  V mu = V{} + 1e-3_r, cos_prev = V{} + INFINITY;
  VI done = VI{};
  n_acc = VI{};
  KeypointArrow ar;
  // _lm.solve_arrow's converged: the last iterate's gradient cosine small (or a zero cost)
  auto converged = [&]() { return (cos_prev <= splat(1e3_r * gtol)) | (cost <= zero); };
  for (int it = 0; it < S.steps; ++it) {
    if (it == S.restart_at) {  // _lm.solve_arrow's restart_at: a second pass from here
      done = done & converged();
      mu = vsel(done, mu, V{} + 1e-3_r);
    }
    bool any_active = false, any_short = false;
    const VI stopped_short = done & ~converged();
    for (int i = 0; i < kL; ++i) {
      any_active = any_active || done[i] == 0;
      any_short = any_short || stopped_short[i] != 0;
    }
    if (!any_active) {
      if (!(it < S.restart_at && any_short)) break;
      it = S.restart_at - 1;  // nothing to do before the restart, where those lanes go on
      continue;
    }
    const VI active = ~done;
    system(std::true_type{}, s, x, &ar);
    V free_[kJ];
    for (int j = 0; j < kJ; ++j) {
      const VI frozen = ((x[j] <= splat(S.lower[j])) & (ar.g[j] > zero)) | ((x[j] >= splat(S.upper[j])) & (ar.g[j] < zero));
      free_[j] = vsel(frozen, zero, one);
    }
    // _lm._gradient_cosine
    const V r2 = 2.0_r * cost;
    V cosine = zero;
    for (int i = 0; i < 6; ++i) cosine = vmax(cosine, vabs(ar.gs[i]) / vsqrt(ar.A[i][i] * r2 + kTiny));
    for (int f = 0; f < 5; ++f)
      for (int j = 0; j < kCount[f]; ++j) {
        const int k = kFirst[f] + j;
        cosine = vmax(cosine, vabs(ar.g[k]) * free_[k] / vsqrt(ar.D[f][j][j] * r2 + kTiny));
      }
    // _lm._step: the Schur complement on the wrist's 6 parameters
    V Sm[6][6], rhs[6];
    for (int i = 0; i < 6; ++i) {
      for (int j = 0; j <= i; ++j) Sm[i][j] = ar.A[i][j];
      Sm[i][i] = ar.A[i][i] + mu * (ar.A[i][i] + eps);
      rhs[i] = ar.gs[i];
    }
    V Y[5][6][5], yb[5][5];
    schur_block<0>(ar, free_, mu, eps, Sm, rhs, Y[0], yb[0]);
    schur_block<1>(ar, free_, mu, eps, Sm, rhs, Y[1], yb[1]);
    schur_block<2>(ar, free_, mu, eps, Sm, rhs, Y[2], yb[2]);
    schur_block<3>(ar, free_, mu, eps, Sm, rhs, Y[3], yb[3]);
    schur_block<4>(ar, free_, mu, eps, Sm, rhs, Y[4], yb[4]);
    V L[6][6], ds[6], dx[kJ];
    cholesky_lanes<6>(Sm, L);
    cholesky_solve_lanes<6>(L, rhs, ds);
    for (int i = 0; i < 6; ++i) ds[i] = zero - ds[i];
    block_update<0>(Y[0], yb[0], ds, free_, dx);
    block_update<1>(Y[1], yb[1], ds, free_, dx);
    block_update<2>(Y[2], yb[2], ds, free_, dx);
    block_update<3>(Y[3], yb[3], ds, free_, dx);
    block_update<4>(Y[4], yb[4], ds, free_, dx);
    V s_try[12], x_try[kJ];
    retract_lanes(s, ds, s_try);
    for (int j = 0; j < kJ; ++j) x_try[j] = vclip(x[j] + dx[j], splat(S.lower[j]), splat(S.upper[j]));
    const V cost_try = system(std::false_type{}, s_try, x_try, nullptr);
    const VI accept = ((cost_try - cost_try) == zero) & (cost_try < cost);
    const VI small = accept & ((cost - cost_try) <= ftol * cost);
    const VI take = active & accept;
    for (int k = 0; k < 12; ++k) s[k] = vsel(take, s_try[k], s[k]);
    for (int j = 0; j < kJ; ++j) x[j] = vsel(take, x_try[j], x[j]);
    cost = vsel(take, cost_try, cost);
    const V damped = vsel(accept, vmax(mu / 3.0_r, V{} + 1e-12_r), vmin(mu * 8.0_r, V{} + 1e10_r));
    mu = vsel(active, damped, mu);
    done = done | small | (cosine <= splat(gtol)) | (mu >= splat(1e10_r));
    n_acc -= take;
    cos_prev = vsel(active, cosine, cos_prev);
  }
  ok = done & converged();
}

// The answer of kL frames of m points: the model points at it (model: the data's frame), the
// data where present (y, zero elsewhere), the pose s and angles x, its cost, which frames
// converged and their steps -> angles (kL x 24), wrist frames (kL x 16), residuals in mm
// (kL x m), result codes, steps, costs (kL each): _ik_points._solve_xla's residuals, their
// median, the sanity checks and the result code.
template <int m>
inline void finish_frames(const V (&model)[m][3], const V (&y)[m][3], const VI (&present)[m], const V (&s)[12],
                          const V (&x)[kJ], V cost, VI ok, VI n_acc, const KeypointSettings& S, Real* __restrict q,
                          Real* __restrict wrist, Real* __restrict resid, int32_t* __restrict code,
                          int32_t* __restrict iters, Real* __restrict cost_out) {
  const V zero = V{} + 0.0_r;
  V res[m];
  for (int i = 0; i < m; ++i) {
    V acc = zero;
    for (int a = 0; a < 3; ++a) {
      const V e = model[i][a] - y[i][a];
      acc = acc + e * e;
    }
    res[i] = vsel(present[i], vsqrt(acc) * 1000.0_r, V{} + NAN);
  }
  V ycols[m * 3];
  alignas(64) Real qb[kL * kJ], sb[kL * 12], rb[kL * m], yb[kL * m * 3], cb[kL];
  alignas(64) IntR okb[kL], nb[kL], pb[m][kL];  // the lanes' integers
  store_lanes<kJ>(x, qb);
  store_lanes<12>(s, sb);
  store_lanes<m>(res, rb);
  for (int i = 0; i < m; ++i)
    for (int a = 0; a < 3; ++a) ycols[3 * i + a] = y[i][a];
  store_lanes<m * 3>(ycols, yb);
  std::memcpy(cb, &cost, sizeof(V));
  std::memcpy(okb, &ok, sizeof(VI));
  std::memcpy(nb, &n_acc, sizeof(VI));
  for (int i = 0; i < m; ++i) std::memcpy(pb[i], &present[i], sizeof(VI));
  for (int h = 0; h < kL; ++h) {
    // _median_present: the median of the present residuals that are not NaN
    Real sorted[m];
    int count = 0;
    for (int i = 0; i < m; ++i) {
      const Real r = rb[h * m + i];
      if (pb[i][h] && r == r) {
        int k = count++;
        for (; k > 0 && sorted[k - 1] > r; --k) sorted[k] = sorted[k - 1];
        sorted[k] = r;
      }
    }
    const Real median = count ? 0.5_r * (sorted[(count - 1) / 2] + sorted[count / 2]) : NAN;
    // a frame that cannot be a hand in metres: too few points, or an implausible extent
    int n_present = 0;
    Real centroid[3] = {0.0_r, 0.0_r, 0.0_r};
    for (int i = 0; i < m; ++i) {
      n_present += pb[i][h] != 0;
      for (int a = 0; a < 3; ++a) centroid[a] += yb[h * m * 3 + 3 * i + a];
    }
    for (int a = 0; a < 3; ++a) centroid[a] /= static_cast<Real>(std::max(n_present, 1));
    Real extent = 0.0_r;
    for (int i = 0; i < m; ++i) {
      if (!pb[i][h]) continue;
      Real acc = 0.0_r;
      for (int a = 0; a < 3; ++a) {
        const Real e = yb[h * m * 3 + 3 * i + a] - centroid[a];
        acc += e * e;
      }
      extent = std::max(extent, std::sqrt(acc));
    }
    const bool sane = n_present >= 6 && extent < 0.5_r && extent > 0.01_r;
    code[h] = !sane ? 3 : (median > S.poor_fit_mm ? 2 : (okb[h] ? 0 : 1));
    iters[h] = nb[h];
    cost_out[h] = cb[h];
    for (int i = 0; i < m; ++i) resid[h * m + i] = rb[h * m + i];
    for (int j = 0; j < kJ; ++j) q[h * kJ + j] = sane ? qb[h * kJ + j] : NAN;
    Real* W = wrist + h * 16;
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) W[4 * r + c] = sb[h * 12 + 3 * r + c];
      W[4 * r + 3] = sb[h * 12 + 9 + r];
    }
    W[12] = 0.0_r; W[13] = 0.0_r; W[14] = 0.0_r; W[15] = 1.0_r;
    if (!sane)
      for (int k = 0; k < 16; ++k) W[k] = NAN;
  }
}

// kL frames: points (kL x 63), weights (kL x 21), priors, starts (kL x 24), start poses
// (kL x 12; read when S.warm) -> angles (kL x 24), wrist frames (kL x 16), residuals in mm
// (kL x 21), result codes, accepted steps, costs (kL each).
void keypoints_block(const Real* __restrict yin, const Real* __restrict win, const Real* __restrict prior,
                     const Real* __restrict q0, const Real* __restrict s0, Real* __restrict q,
                     Real* __restrict wrist, Real* __restrict resid, int32_t* __restrict code,
                     int32_t* __restrict iters, Real* __restrict cost_out, const Geometry& g,
                     const KeypointSettings& S) {
  const V zero = V{} + 0.0_r;
  KeypointData d;
  V yraw[kPoints * 3], wraw[kPoints];
  load_lanes<kPoints * 3>(yin, yraw);
  load_lanes<kPoints>(win, wraw);
  load_lanes<kJ>(prior, d.prior);
  VI present[kPoints];
  for (int i = 0; i < kPoints; ++i) {
    VI finite = VI{} - 1;
    for (int a = 0; a < 3; ++a) finite &= (yraw[3 * i + a] - yraw[3 * i + a]) == zero;
    present[i] = finite & (wraw[i] > zero);
    for (int a = 0; a < 3; ++a) d.y[i][a] = vsel(present[i], yraw[3 * i + a], zero);
    d.w[i] = vsel(present[i], wraw[i], zero);
  }
  V s[12], x[kJ];
  if (S.warm) {
    load_lanes<12>(s0, s);
    load_lanes<kJ>(q0, x);
  } else {
    keypoint_seed(d, g, S, s, x);
  }
  V cost;
  VI ok, n_acc;
  arrow_lm([&](auto derivatives, const V (&ss)[12], const V (&xx)[kJ], KeypointArrow* out) {
    return keypoint_system<decltype(derivatives)::value>(d, ss, xx, g, S.pw2, out);
  }, S, s, x, cost, ok, n_acc);
  V model[kPoints][3];
  keypoint_model(s, x, g, model);
  finish_frames<kPoints>(model, d.y, present, s, x, cost, ok, n_acc, S, q, wrist, resid, code, iters, cost_out);
}

void keypoints_range(const Real* y, const Real* w, const Real* prior, const Real* q0, const Real* s0, Real* q,
                     Real* wrist, Real* resid, int32_t* code, int32_t* iters, Real* cost, int64_t begin,
                     int64_t end, const Geometry& g, const KeypointSettings& S) {
  int64_t i = begin;
  for (; i + kL <= end; i += kL)
    keypoints_block(y + i * 63, w + i * 21, prior + i * kJ, q0 + i * kJ, s0 + i * 12, q + i * kJ, wrist + i * 16,
                    resid + i * 21, code + i, iters + i, cost + i, g, S);
  if (i < end) {  // the tail, padded with missing points (invalid frames, cheap)
    alignas(64) Real yb[kL * 63], wb[kL * 21] = {0.0_r}, pb[kL * kJ] = {0.0_r}, qb0[kL * kJ] = {0.0_r},
                      sb0[kL * 12] = {0.0_r};
    alignas(64) Real qb[kL * kJ], wrb[kL * 16], rb[kL * 21], cb[kL];
    int32_t codeb[kL], ib[kL];
    std::fill(yb, yb + kL * 63, NAN);
    const int64_t m = end - i;
    std::memcpy(yb, y + i * 63, sizeof(Real) * m * 63);
    std::memcpy(wb, w + i * 21, sizeof(Real) * m * 21);
    std::memcpy(pb, prior + i * kJ, sizeof(Real) * m * kJ);
    std::memcpy(qb0, q0 + i * kJ, sizeof(Real) * m * kJ);
    std::memcpy(sb0, s0 + i * 12, sizeof(Real) * m * 12);
    keypoints_block(yb, wb, pb, qb0, sb0, qb, wrb, rb, codeb, ib, cb, g, S);
    std::memcpy(q + i * kJ, qb, sizeof(Real) * m * kJ);
    std::memcpy(wrist + i * 16, wrb, sizeof(Real) * m * 16);
    std::memcpy(resid + i * 21, rb, sizeof(Real) * m * 21);
    std::memcpy(code + i, codeb, sizeof(int32_t) * m);
    std::memcpy(iters + i, ib, sizeof(int32_t) * m);
    std::memcpy(cost + i, cb, sizeof(Real) * m);
  }
}
