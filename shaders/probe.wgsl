// probe.wgsl: the smallest useful GPU round trip, the yardstick the fused kernels are measured
//   against ("within k x of a bare submit-and-readback on the same adapter").
//   y[i] = x[i] + 1 for i < N, one invocation per element.
// Bindings (group 0): 0 x [N] (read), 1 y [N] (read_write).
// Workgroups: ceil(N / WG); WG invocations.
// CPU reference: x + 1 (checked by runtime/tests/wgsl.rs, probe_round_trip_is_exact).

// @constants (rewritten by the host)
const N: u32 = 70u;
const WG: u32 = 64u;
// @end-constants

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i < N) {
        y[i] = x[i] + 1.0;
    }
}
