// Per-Gaussian and per-pixel maths shared by the C++ and CUDA kernels (docs/design.md, "Rasterizer numerics").
// Every formula here mirrors genls_cli/ops/torch_backend.py operation for operation, so that the
// kernels and the reference agree to rounding; the pixel-level decisions (skip, stop) agree
// exactly when both see the same projected inputs.
#pragma once

#include <math.h>
#include "genls_constants.h"

#ifdef __CUDACC__
#define GENLS_HD __host__ __device__ __forceinline__
#else
#define GENLS_HD inline
#endif

namespace genls {

struct Camera {
  float R[9];  // world-to-camera rotation, row major
  float t[3];
  float fx, fy, cx, cy;
  int width, height;
};

struct Projected {
  float mx, my;     // 2D mean in pixels
  float ca, cb, cc; // conic [[ca, cb], [cb, cc]]
  float depth;
  float opacity;    // after antialiasing
  int rx, ry;       // screen extent in pixels (0 = culled)
};

// One visible Gaussian's projection into the (N, 2) means2d, (N, 3) conics, (N,) opacities and
// (N, 2) radii arrays every backend returns (depths are written for every Gaussian by the caller).
GENLS_HD void store_projected(const Projected& p, long long g, float* means2d, float* conics, float* opac,
                              int* radii) {
  means2d[2 * g] = p.mx;
  means2d[2 * g + 1] = p.my;
  conics[3 * g] = p.ca;
  conics[3 * g + 1] = p.cb;
  conics[3 * g + 2] = p.cc;
  opac[g] = p.opacity;
  radii[2 * g] = p.rx;
  radii[2 * g + 1] = p.ry;
}

// Intermediates of the projection that the backward pass needs again.
struct ProjCache {
  float x, y, z;          // camera-space mean
  float qn[4];            // normalised quaternion
  float qnorm;
  float Rq[9];            // rotation of the Gaussian
  float M[9];             // Rq * diag(scale)
  float Sc[9];            // camera-space covariance
  float tx, ty;           // frustum-clamped x, y
  bool x_in, y_in;        // x/z and y/z inside the clamp range
  float J00, J02, J11, J12;
  float a0, b, c0;        // 2D covariance before the blur
  float a, c, det, det_orig;
  float ca, cb, cc;       // conic
  float comp;             // antialiasing factor (1 without antialiasing)
};

GENLS_HD float clampf(float v, float lo, float hi) { return v < lo ? lo : (v > hi ? hi : v); }

// Forward projection with every intermediate stored in `k`. Returns false when culled.
GENLS_HD bool project_core(const float* mean, const float* quat, const float* scale, float opacity,
                           const Camera& cam, bool antialias, ProjCache& k, Projected& out) {
  const float* R = cam.R;
  k.x = R[0] * mean[0] + R[1] * mean[1] + R[2] * mean[2] + cam.t[0];
  k.y = R[3] * mean[0] + R[4] * mean[1] + R[5] * mean[2] + cam.t[1];
  k.z = R[6] * mean[0] + R[7] * mean[1] + R[8] * mean[2] + cam.t[2];
  const float z = k.z;
  if (!(z > (float)GENLS_NEAR_PLANE && z < (float)GENLS_FAR_PLANE)) return false;

  k.qnorm = sqrtf(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
  for (int i = 0; i < 4; ++i) k.qn[i] = quat[i] / k.qnorm;
  const float w = k.qn[0], x = k.qn[1], y = k.qn[2], qz = k.qn[3];
  float* Rq = k.Rq;
  Rq[0] = 1 - 2 * (y * y + qz * qz); Rq[1] = 2 * (x * y - w * qz);     Rq[2] = 2 * (x * qz + w * y);
  Rq[3] = 2 * (x * y + w * qz);      Rq[4] = 1 - 2 * (x * x + qz * qz); Rq[5] = 2 * (y * qz - w * x);
  Rq[6] = 2 * (x * qz - w * y);      Rq[7] = 2 * (y * qz + w * x);     Rq[8] = 1 - 2 * (x * x + y * y);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) k.M[i * 3 + j] = Rq[i * 3 + j] * scale[j];
  float S[9];  // world covariance M M^T
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      S[i * 3 + j] = k.M[i * 3 + 0] * k.M[j * 3 + 0] + k.M[i * 3 + 1] * k.M[j * 3 + 1] + k.M[i * 3 + 2] * k.M[j * 3 + 2];
  float RS[9];  // R S
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      RS[i * 3 + j] = R[i * 3 + 0] * S[0 * 3 + j] + R[i * 3 + 1] * S[1 * 3 + j] + R[i * 3 + 2] * S[2 * 3 + j];
  for (int i = 0; i < 3; ++i)  // (R S) R^T
    for (int j = 0; j < 3; ++j)
      k.Sc[i * 3 + j] = RS[i * 3 + 0] * R[j * 3 + 0] + RS[i * 3 + 1] * R[j * 3 + 1] + RS[i * 3 + 2] * R[j * 3 + 2];

  const float fx = cam.fx, fy = cam.fy;
  const float tan_fovx = 0.5f * cam.width / fx, tan_fovy = 0.5f * cam.height / fy;
  const float lxp = (cam.width - cam.cx) / fx + GENLS_FOV_MARGIN * tan_fovx;
  const float lxn = cam.cx / fx + GENLS_FOV_MARGIN * tan_fovx;
  const float lyp = (cam.height - cam.cy) / fy + GENLS_FOV_MARGIN * tan_fovy;
  const float lyn = cam.cy / fy + GENLS_FOV_MARGIN * tan_fovy;
  const float ux = k.x / z, uy = k.y / z;
  k.x_in = ux >= -lxn && ux <= lxp;
  k.y_in = uy >= -lyn && uy <= lyp;
  k.tx = z * clampf(ux, -lxn, lxp);
  k.ty = z * clampf(uy, -lyn, lyp);
  k.J00 = fx / z;
  k.J02 = -fx * k.tx / (z * z);
  k.J11 = fy / z;
  k.J12 = -fy * k.ty / (z * z);

  const float* Sc = k.Sc;
  // J Sc J^T with J = [[J00, 0, J02], [0, J11, J12]]
  const float A0 = k.J00 * Sc[0] + k.J02 * Sc[6], A1 = k.J00 * Sc[1] + k.J02 * Sc[7], A2 = k.J00 * Sc[2] + k.J02 * Sc[8];
  const float B1 = k.J11 * Sc[4] + k.J12 * Sc[7], B2 = k.J11 * Sc[5] + k.J12 * Sc[8];
  k.a0 = A0 * k.J00 + A2 * k.J02;
  k.b = A1 * k.J11 + A2 * k.J12;
  k.c0 = B1 * k.J11 + B2 * k.J12;
  k.det_orig = k.a0 * k.c0 - k.b * k.b;
  k.a = k.a0 + GENLS_EPS2D;
  k.c = k.c0 + GENLS_EPS2D;
  k.det = k.a * k.c - k.b * k.b;
  if (!(k.det > 0.f)) return false;
  k.ca = k.c / k.det;
  k.cb = -k.b / k.det;
  k.cc = k.a / k.det;
  k.comp = 1.f;
  float opac = opacity;
  if (antialias) {
    const float ratio = k.det_orig / k.det;
    k.comp = ratio > 0.f ? sqrtf(ratio) : 0.f;
    opac = opacity * k.comp;
  }
  if (!(opac >= GENLS_ALPHA_MIN)) return false;
  out.mx = fx * k.x / z + cam.cx;
  out.my = fy * k.y / z + cam.cy;
  const float extent = fminf(sqrtf(2.0f * logf(opac / GENLS_ALPHA_MIN)), GENLS_EXTENT_MAX);
  const float rx = ceilf(extent * sqrtf(k.a)), ry = ceilf(extent * sqrtf(k.c));
  if (!(rx > 0.f && ry > 0.f)) return false;
  if (!(out.mx + rx > 0.f && out.mx - rx < (float)cam.width && out.my + ry > 0.f && out.my - ry < (float)cam.height))
    return false;
  out.ca = k.ca; out.cb = k.cb; out.cc = k.cc;
  out.depth = z;
  out.opacity = opac;
  out.rx = (int)rx;
  out.ry = (int)ry;
  return true;
}

// Backward of project_core for one visible Gaussian. Inputs: gradients of the projected
// quantities; outputs are ADDED to v_mean[3], v_quat[4], v_scale[3], v_opacity.
GENLS_HD void project_backward_core(const float* scale, float opacity, const Camera& cam, bool antialias,
                                    const ProjCache& k, float v_mx, float v_my, float v_ca, float v_cb,
                                    float v_cc, float v_depth, float v_opac, float* v_mean, float* v_quat,
                                    float* v_scale, float* v_opacity) {
  const float fx = cam.fx, fy = cam.fy;
  const float z = k.z;
  // conic = inverse(cov2d): G = -Cm V Cm, V = [[v_ca, v_cb/2], [v_cb/2, v_cc]]
  const float A = k.ca, B = k.cb, Cc = k.cc;
  const float CV00 = A * v_ca + B * 0.5f * v_cb, CV01 = A * 0.5f * v_cb + B * v_cc;
  const float CV10 = B * v_ca + Cc * 0.5f * v_cb, CV11 = B * 0.5f * v_cb + Cc * v_cc;
  float g_a = -(CV00 * A + CV01 * B);
  float g_b = -2.f * (CV00 * B + CV01 * Cc);  // gradient of the (shared) off-diagonal parameter
  float g_c = -(CV10 * B + CV11 * Cc);
  float v_o = v_opac;
  if (antialias) {
    v_o = v_opac * k.comp;
    if (k.comp > 0.f) {
      const float v_ratio = v_opac * opacity * 0.5f / k.comp;
      const float v_det_orig = v_ratio / k.det;
      const float v_det = -v_ratio * k.det_orig / (k.det * k.det);
      g_a += v_det_orig * k.c0 + v_det * k.c;
      g_c += v_det_orig * k.a0 + v_det * k.a;
      g_b += -2.f * k.b * (v_det_orig + v_det);
    }
  }
  *v_opacity += v_o;
  // G' = [[g_a, g_b/2], [g_b/2, g_c]] is the gradient of the symmetric 2x2 covariance.
  const float G00 = g_a, G01 = 0.5f * g_b, G11 = g_c;
  const float J0[3] = {k.J00, 0.f, k.J02}, J1[3] = {0.f, k.J11, k.J12};
  // v_Sc = J^T G' J
  float GJ0[3], GJ1[3];
  for (int i = 0; i < 3; ++i) {
    GJ0[i] = G00 * J0[i] + G01 * J1[i];
    GJ1[i] = G01 * J0[i] + G11 * J1[i];
  }
  float vSc[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) vSc[i * 3 + j] = J0[i] * GJ0[j] + J1[i] * GJ1[j];
  // v_J = 2 G' J Sc
  const float* Sc = k.Sc;
  float JS0[3], JS1[3];
  for (int j = 0; j < 3; ++j) {
    JS0[j] = k.J00 * Sc[0 * 3 + j] + k.J02 * Sc[2 * 3 + j];
    JS1[j] = k.J11 * Sc[1 * 3 + j] + k.J12 * Sc[2 * 3 + j];
  }
  const float vJ00 = 2.f * (G00 * JS0[0] + G01 * JS1[0]);
  const float vJ02 = 2.f * (G00 * JS0[2] + G01 * JS1[2]);
  const float vJ11 = 2.f * (G01 * JS0[1] + G11 * JS1[1]);
  const float vJ12 = 2.f * (G01 * JS0[2] + G11 * JS1[2]);

  // J and the 2D mean as functions of the camera-space mean (x, y, z)
  const float z2 = z * z, z3 = z2 * z;
  const float dtx_dx = k.x_in ? 1.f : 0.f, dtx_dz = k.x_in ? 0.f : k.tx / z;
  const float dty_dy = k.y_in ? 1.f : 0.f, dty_dz = k.y_in ? 0.f : k.ty / z;
  float v_x = vJ02 * (-fx * dtx_dx / z2) + v_mx * fx / z;
  float v_y = vJ12 * (-fy * dty_dy / z2) + v_my * fy / z;
  float v_z = vJ00 * (-fx / z2) + vJ11 * (-fy / z2)
            + vJ02 * (-fx * dtx_dz / z2 + 2.f * fx * k.tx / z3)
            + vJ12 * (-fy * dty_dz / z2 + 2.f * fy * k.ty / z3)
            - v_mx * fx * k.x / z2 - v_my * fy * k.y / z2 + v_depth;
  const float* R = cam.R;
  for (int j = 0; j < 3; ++j) v_mean[j] += R[0 * 3 + j] * v_x + R[1 * 3 + j] * v_y + R[2 * 3 + j] * v_z;

  // v_S = R^T v_Sc R (world covariance); v_M = 2 v_S M
  float T1[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      T1[i * 3 + j] = R[0 * 3 + i] * vSc[0 * 3 + j] + R[1 * 3 + i] * vSc[1 * 3 + j] + R[2 * 3 + i] * vSc[2 * 3 + j];
  float vS[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      vS[i * 3 + j] = T1[i * 3 + 0] * R[0 * 3 + j] + T1[i * 3 + 1] * R[1 * 3 + j] + T1[i * 3 + 2] * R[2 * 3 + j];
  float vM[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      vM[i * 3 + j] = 2.f * (vS[i * 3 + 0] * k.M[0 * 3 + j] + vS[i * 3 + 1] * k.M[1 * 3 + j] + vS[i * 3 + 2] * k.M[2 * 3 + j]);
  // M = Rq diag(scale)
  float vR[9];
  for (int j = 0; j < 3; ++j) {
    float acc = 0.f;
    for (int i = 0; i < 3; ++i) {
      acc += vM[i * 3 + j] * k.Rq[i * 3 + j];
      vR[i * 3 + j] = vM[i * 3 + j] * scale[j];
    }
    v_scale[j] += acc;
  }
  const float w = k.qn[0], x = k.qn[1], y = k.qn[2], qz = k.qn[3];
  float vq[4];
  vq[0] = 2.f * (-qz * vR[1] + y * vR[2] + qz * vR[3] - x * vR[5] - y * vR[6] + x * vR[7]);
  vq[1] = 2.f * (y * vR[1] + qz * vR[2] + y * vR[3] - 2.f * x * vR[4] - w * vR[5] + qz * vR[6] + w * vR[7] - 2.f * x * vR[8]);
  vq[2] = 2.f * (-2.f * y * vR[0] + x * vR[1] + w * vR[2] + x * vR[3] + qz * vR[5] - w * vR[6] + qz * vR[7] - 2.f * y * vR[8]);
  vq[3] = 2.f * (-2.f * qz * vR[0] - w * vR[1] + x * vR[2] + w * vR[3] - 2.f * qz * vR[4] + y * vR[5] + x * vR[6] + y * vR[7]);
  const float dot = w * vq[0] + x * vq[1] + y * vq[2] + qz * vq[3];
  for (int i = 0; i < 4; ++i) v_quat[i] += (vq[i] - k.qn[i] * dot) / k.qnorm;
}

// exp(x) for float32, the one used by every backend so that they agree bit for bit: Cody-Waite
// range reduction (x = n ln2 + r, n rounded to nearest even with the 1.5 * 2^23 trick) and the
// Cephes degree-7 polynomial for exp(r), each operation rounded separately (no FMA), then
// 2^n by building the float's exponent bits. Accurate to about 1 ulp on [-87, 88].
#define GENLS_EXP_LO -87.0f
#define GENLS_EXP_HI 88.0f
#define GENLS_LOG2E 1.44269504088896341f
#define GENLS_ROUND_MAGIC 12582912.0f
#define GENLS_LN2_HI 0.693359375f
#define GENLS_LN2_LO -2.12194440e-4f
#define GENLS_EXP_P0 1.9875691500e-4f
#define GENLS_EXP_P1 1.3981999507e-3f
#define GENLS_EXP_P2 8.3334519073e-3f
#define GENLS_EXP_P3 4.1665795894e-2f
#define GENLS_EXP_P4 1.6666665459e-1f
#define GENLS_EXP_P5 5.0000001201e-1f

GENLS_HD float genls_exp(float x) {
  x = x < GENLS_EXP_LO ? GENLS_EXP_LO : (x > GENLS_EXP_HI ? GENLS_EXP_HI : x);
  const float n = (x * GENLS_LOG2E + GENLS_ROUND_MAGIC) - GENLS_ROUND_MAGIC;
  float r = x - n * GENLS_LN2_HI;
  r = r - n * GENLS_LN2_LO;
  const float z = r * r;
  float p = GENLS_EXP_P0;
  p = p * r + GENLS_EXP_P1;
  p = p * r + GENLS_EXP_P2;
  p = p * r + GENLS_EXP_P3;
  p = p * r + GENLS_EXP_P4;
  p = p * r + GENLS_EXP_P5;
  const float y = p * z + r + 1.0f;
  union { int i; float f; } scale;
  scale.i = ((int)n + 127) << 23;
  return y * scale.f;
}

// The exponent of a Gaussian at a pixel offset (dx, dy) = mean - pixel centre.
GENLS_HD float gauss_sigma(float ca, float cb, float cc, float dx, float dy) {
  return 0.5f * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
}

}  // namespace genls
