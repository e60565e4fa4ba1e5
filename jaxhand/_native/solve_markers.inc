// solve_markers on SIMD lanes (included by fingertip_poses.cc after solve_keypoints.inc, whose
// arrow LM, point sums, rigid fit and answer it shares): jaxhand/_ik_points.py's _problem on
// a marker layout (_markers._marker_layout: points fixed in the wrist frame, and per finger
// points at offsets in its DH frames), its palm seed (_palm_seed: the wrist pose by a rigid
// fit of the palm points against the hand at the prior, the angles at the prior) and the
// same result. The layout is data (JaxhandMarkerLayout), so one build serves every marker
// set; the Python side pads the points to kMaxMarkers (absent, weight zero).

using MarkerLayout = JaxhandMarkerLayoutT<Real>;

struct MarkerData {
  V y[kMaxMarkers][3];
  V w[kMaxMarkers];
  V prior[kJ];
};

// Finger F's DH frames in chain coordinates (_fk._thumb_frames / _finger_frames) from its
// angles x: rotations R[k] and origins o[k], and the sines and cosines of its effective
// angles.
template <int F>
__attribute__((always_inline)) inline void finger_frames_lanes(const V (&x)[5], const Geometry& g, V (&R)[5][3][3],
                                                               V (&o)[5][3]) {
  constexpr int n = kCount[F];
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  V e[5], s[5], c[5];
  for (int i = 0; i < n; ++i) e[i] = x[i];
  for (int i = (F == 0 ? 2 : 3); i < n; ++i) e[i] = e[i - 1] + e[i];  // effective angles
  for (int i = 0; i < n; ++i) sincos_lanes(e[i], s[i], c[i]);
  const V c1 = c[0], s1 = s[0];
  // frame 0: Rz(t1) Rx(pi/2)
  R[0][0][0] = c1; R[0][0][1] = zero; R[0][0][2] = s1;
  R[0][1][0] = s1; R[0][1][1] = zero; R[0][1][2] = zero - c1;
  R[0][2][0] = zero; R[0][2][1] = one; R[0][2][2] = zero;
  if constexpr (F == 0) {
    const Real* L = g.thumb;
    o[0][0] = zero; o[0][1] = zero; o[0][2] = zero;
    V px = zero, py = zero;
    for (int k = 1; k < 4; ++k) {  // Rz(t1) Rx(pi/2) Rz(phi_k) at the end of L_k
      px = px + L[k - 1] * c[k];
      py = py + L[k - 1] * s[k];
      o[k][0] = c1 * px; o[k][1] = s1 * px; o[k][2] = py;
      R[k][0][0] = c1 * c[k]; R[k][0][1] = zero - c1 * s[k]; R[k][0][2] = s1;
      R[k][1][0] = s1 * c[k]; R[k][1][1] = zero - s1 * s[k]; R[k][1][2] = zero - c1;
      R[k][2][0] = s[k]; R[k][2][1] = c[k]; R[k][2][2] = zero;
    }
  } else {
    const Real* L = g.fingers[F - 1];
    const V c2 = c[1], s2 = s[1];
    o[0][0] = c1 * L[0]; o[0][1] = s1 * L[0]; o[0][2] = zero;
    for (int a = 0; a < 3; ++a) o[1][a] = o[0][a];
    auto rz1 = [&](const V (&M)[3][3], V (&out)[3][3]) {  // Rz(t1) M
      for (int j = 0; j < 3; ++j) {
        out[0][j] = c1 * M[0][j] - s1 * M[1][j];
        out[1][j] = s1 * M[0][j] + c1 * M[1][j];
        out[2][j] = M[2][j];
      }
    };
    {
      const V M[3][3] = {{c2, zero, zero - s2}, {zero, one, zero}, {s2, zero, c2}};  // Ry(-t2)
      rz1(M, R[1]);
    }
    V px = zero, py = zero;
    for (int k = 2; k < 5; ++k) {  // Rz(t1) Ry(-t2) Rz(phi_k) at the end of L_{k+3}
      px = px + L[k - 1] * c[k];
      py = py + L[k - 1] * s[k];
      const V m0 = L[0] + c2 * px, m1 = py, m2 = s2 * px;
      o[k][0] = c1 * m0 - s1 * m1; o[k][1] = s1 * m0 + c1 * m1; o[k][2] = m2;
      const V M[3][3] = {{c2 * c[k], zero - c2 * s[k], zero - s2}, {s[k], c[k], zero},
                         {s2 * c[k], zero - s2 * s[k], c2}};
      rz1(M, R[k]);
    }
  }
}

// Finger F's marker points P (the wrist frame) at its angles x (_markers._finger_point_columns
// with offsets) and, with Velocities, their velocities dP[i][j] under joint j <= the point's
// frame (_markers._joint_velocities: z_j x (P - o_j), mirrored, rotated by the base).
template <int F, bool Velocities>
__attribute__((always_inline)) inline void finger_markers(const V (&x)[5], const Geometry& g, const MarkerLayout& lay,
                                                          V (&P)[kMaxFingerMarkers][3],
                                                          V (&dP)[kMaxFingerMarkers][5][3]) {
  constexpr int n = kCount[F];
  const V zero = V{} + 0.0_r;
  V R[5][3][3], o[5][3];
  finger_frames_lanes<F>(x, g, R, o);
  const Real(*B)[4] = g.bases[F];
  const int np = lay.count[F];
  for (int i = 0; i < np; ++i) {
    const int fr = lay.frame[F][i];
    const Real* off = lay.offset[F][i];
    V p[3];
    for (int r = 0; r < 3; ++r) p[r] = o[fr][r] + R[fr][r][0] * off[0] + R[fr][r][1] * off[1] + R[fr][r][2] * off[2];
    const V pz = g.left ? zero - p[2] : p[2];
    for (int r = 0; r < 3; ++r) P[i][r] = B[r][3] + B[r][0] * p[0] + B[r][1] * p[1] + B[r][2] * pz;
    if constexpr (Velocities) {
      for (int j = 0; j <= fr && j < n; ++j) {
        V ax[3], d[3];
        if (j == 0) {
          ax[0] = zero; ax[1] = zero; ax[2] = zero + 1.0_r;
          for (int a = 0; a < 3; ++a) d[a] = p[a];
        } else {  // joint j turns about frame j - 1's z axis, through its origin
          for (int a = 0; a < 3; ++a) { ax[a] = R[j - 1][a][2]; d[a] = p[a] - o[j - 1][a]; }
        }
        V v[3] = {ax[1] * d[2] - ax[2] * d[1], ax[2] * d[0] - ax[0] * d[2], ax[0] * d[1] - ax[1] * d[0]};
        if (g.left) v[2] = zero - v[2];
        for (int r = 0; r < 3; ++r) dP[i][j][r] = B[r][0] * v[0] + B[r][1] * v[1] + B[r][2] * v[2];
      }
    }
  }
}

// Finger F's share of the cost (its markers and its prior) at (s, x), into sums; with
// Derivatives its gradient, D and B parts into out (keypoint_block on the layout's points).
template <int F, bool Derivatives>
__attribute__((always_inline)) inline void marker_block(const MarkerData& d, const MarkerLayout& lay, const V (&s)[12],
                                                        const V (&x)[kJ], const Geometry& g, Real pw2,
                                                        PointSums& sums, KeypointArrow* out) {
  constexpr int o = kFirst[F], n = kCount[F];
  const V zero = V{} + 0.0_r;
  const int np = lay.count[F];
  V xf[5], P[kMaxFingerMarkers][3], dP[kMaxFingerMarkers][5][3];
  for (int i = 0; i < n; ++i) xf[i] = x[o + i];
  finger_markers<F, Derivatives>(xf, g, lay, P, dP);
  V e[kMaxFingerMarkers][3];
  PointSums own;
  zero_sums(own);
  for (int i = 0; i < np; ++i) {
    V yw[3];
    to_wrist(s, d.y[lay.index[F][i]], yw);
    for (int a = 0; a < 3; ++a) e[i][a] = P[i][a] - yw[a];
    add_point(own, P[i], e[i], d.w[lay.index[F][i]]);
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
        if (j > lay.frame[F][i]) continue;
        const V* v = dP[i][j];
        const V w = d.w[lay.index[F][i]];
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
          if (j > lay.frame[F][i] || k > lay.frame[F][i]) continue;
          const V* u = dP[i][j];
          const V* v = dP[i][k];
          acc = acc + d.w[lay.index[F][i]] * (u[0] * v[0] + u[1] * v[1] + u[2] * v[2]);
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

// Half the weighted sum of squares at (s, x); with Derivatives, the arrow's parts into out
template <bool Derivatives>
inline V marker_system(const MarkerData& d, const MarkerLayout& lay, const V (&s)[12], const V (&x)[kJ],
                       const Geometry& g, Real pw2, KeypointArrow* out) {
  const V zero = V{} + 0.0_r;
  PointSums sums;
  zero_sums(sums);
  for (int i = 0; i < kMaxMarkers; ++i) {  // the points fixed in the wrist frame
    if (!lay.palm[i]) continue;
    V P[3], yw[3], e[3];
    for (int a = 0; a < 3; ++a) P[a] = zero + lay.palm_model[i][a];
    to_wrist(s, d.y[i], yw);
    for (int a = 0; a < 3; ++a) e[a] = P[a] - yw[a];
    add_point(sums, P, e, d.w[i]);
  }
  marker_block<0, Derivatives>(d, lay, s, x, g, pw2, sums, out);
  marker_block<1, Derivatives>(d, lay, s, x, g, pw2, sums, out);
  marker_block<2, Derivatives>(d, lay, s, x, g, pw2, sums, out);
  marker_block<3, Derivatives>(d, lay, s, x, g, pw2, sums, out);
  marker_block<4, Derivatives>(d, lay, s, x, g, pw2, sums, out);
  if constexpr (Derivatives) shared_rows(sums, s, out);
  return sums.cost;
}

// The layout's points of kL hands at (s, x) in the data's frame (R P + t); a padding slot
// (no point of the layout) is zero
inline void marker_model(const V (&s)[12], const V (&x)[kJ], const Geometry& g, const MarkerLayout& lay,
                         V (&out)[kMaxMarkers][3]) {
  const V zero = V{} + 0.0_r;
  V P[kMaxMarkers][3];
  for (int i = 0; i < kMaxMarkers; ++i)
    for (int a = 0; a < 3; ++a) P[i][a] = lay.palm[i] ? zero + lay.palm_model[i][a] : zero;
  auto finger = [&](auto F_) {
    constexpr int F = decltype(F_)::value;
    V xf[5], Pf[kMaxFingerMarkers][3], dP[kMaxFingerMarkers][5][3];
    for (int i = 0; i < kCount[F]; ++i) xf[i] = x[kFirst[F] + i];
    finger_markers<F, false>(xf, g, lay, Pf, dP);
    for (int i = 0; i < lay.count[F]; ++i)
      for (int a = 0; a < 3; ++a) P[lay.index[F][i]][a] = Pf[i][a];
  };
  finger(std::integral_constant<int, 0>{});
  finger(std::integral_constant<int, 1>{});
  finger(std::integral_constant<int, 2>{});
  finger(std::integral_constant<int, 3>{});
  finger(std::integral_constant<int, 4>{});
  for (int i = 0; i < kMaxMarkers; ++i)
    for (int a = 0; a < 3; ++a)
      out[i][a] = s[9 + a] + s[3 * a] * P[i][0] + s[3 * a + 1] * P[i][1] + s[3 * a + 2] * P[i][2];
}

// kL frames: points (kL x kMaxMarkers x 3), weights (kL x kMaxMarkers), priors, starts
// (kL x 24), start poses (kL x 12; read when S.warm) -> angles, wrist frames, residuals in mm
// (kL x kMaxMarkers), result codes, accepted steps, costs, as keypoints_block.
void markers_block(const Real* __restrict yin, const Real* __restrict win, const Real* __restrict prior,
                   const Real* __restrict q0, const Real* __restrict s0, Real* __restrict q,
                   Real* __restrict wrist, Real* __restrict resid, int32_t* __restrict code,
                   int32_t* __restrict iters, Real* __restrict cost_out, const Geometry& g,
                   const KeypointSettings& S, const MarkerLayout& lay) {
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  MarkerData d;
  V yraw[kMaxMarkers * 3], wraw[kMaxMarkers];
  load_lanes<kMaxMarkers * 3>(yin, yraw);
  load_lanes<kMaxMarkers>(win, wraw);
  load_lanes<kJ>(prior, d.prior);
  VI present[kMaxMarkers];
  for (int i = 0; i < kMaxMarkers; ++i) {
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
  } else {  // _palm_seed: the palm points' rigid fit against the hand at the prior; the prior
    V rest[kMaxMarkers][3];
    const V eye[12] = {one, zero, zero, zero, one, zero, zero, zero, one, zero, zero, zero};
    marker_model(eye, d.prior, g, lay, rest);
    bool palm[kMaxMarkers];
    for (int i = 0; i < kMaxMarkers; ++i) palm[i] = lay.palm[i] != 0;
    wrist_fit_lanes<kMaxMarkers>(rest, d.y, d.w, palm, s);
    for (int j = 0; j < kJ; ++j) x[j] = d.prior[j];
  }
  for (int j = 0; j < kJ; ++j) x[j] = vclip(x[j], splat(S.lower[j]), splat(S.upper[j]));
  V cost;
  VI ok, n_acc;
  arrow_lm([&](auto derivatives, const V (&ss)[12], const V (&xx)[kJ], KeypointArrow* out) {
    return marker_system<decltype(derivatives)::value>(d, lay, ss, xx, g, S.pw2, out);
  }, S, s, x, cost, ok, n_acc);
  V model[kMaxMarkers][3];
  marker_model(s, x, g, lay, model);
  finish_frames<kMaxMarkers>(model, d.y, present, s, x, cost, ok, n_acc, S, q, wrist, resid, code, iters, cost_out);
}

void markers_range(const Real* y, const Real* w, const Real* prior, const Real* q0, const Real* s0, Real* q,
                   Real* wrist, Real* resid, int32_t* code, int32_t* iters, Real* cost, int64_t begin,
                   int64_t end, const Geometry& g, const KeypointSettings& S, const MarkerLayout& lay) {
  constexpr int m = kMaxMarkers;
  int64_t i = begin;
  for (; i + kL <= end; i += kL)
    markers_block(y + i * m * 3, w + i * m, prior + i * kJ, q0 + i * kJ, s0 + i * 12, q + i * kJ, wrist + i * 16,
                  resid + i * m, code + i, iters + i, cost + i, g, S, lay);
  if (i < end) {  // the tail, padded with missing points (invalid frames, cheap)
    alignas(64) Real yb[kL * m * 3], wb[kL * m] = {0.0_r}, pb[kL * kJ] = {0.0_r}, qb0[kL * kJ] = {0.0_r},
                      sb0[kL * 12] = {0.0_r};
    alignas(64) Real qb[kL * kJ], wrb[kL * 16], rb[kL * m], cb[kL];
    int32_t codeb[kL], ib[kL];
    std::fill(yb, yb + kL * m * 3, NAN);
    const int64_t k = end - i;
    std::memcpy(yb, y + i * m * 3, sizeof(Real) * k * m * 3);
    std::memcpy(wb, w + i * m, sizeof(Real) * k * m);
    std::memcpy(pb, prior + i * kJ, sizeof(Real) * k * kJ);
    std::memcpy(qb0, q0 + i * kJ, sizeof(Real) * k * kJ);
    std::memcpy(sb0, s0 + i * 12, sizeof(Real) * k * 12);
    markers_block(yb, wb, pb, qb0, sb0, qb, wrb, rb, codeb, ib, cb, g, S, lay);
    std::memcpy(q + i * kJ, qb, sizeof(Real) * k * kJ);
    std::memcpy(wrist + i * 16, wrb, sizeof(Real) * k * 16);
    std::memcpy(resid + i * m, rb, sizeof(Real) * k * m);
    std::memcpy(code + i, codeb, sizeof(int32_t) * k);
    std::memcpy(iters + i, ib, sizeof(int32_t) * k);
    std::memcpy(cost + i, cb, sizeof(Real) * k);
  }
}
