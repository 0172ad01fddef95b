"""Go2 x R + box, N worlds, Newton 1.8 (CPU probe)."""
import time, math, numpy as np, warp as wp, newton
from newton import JointTargetMode

import os
GO2_MJCF = os.environ.get("GO2_MJCF", os.path.join(os.path.dirname(__file__), "go2_noact.xml"))
# Isaac Lab UNITREE_GO2_CFG init_state joint_pos
DEFAULT_Q = {"FL_hip_joint": 0.1, "FR_hip_joint": -0.1, "RL_hip_joint": 0.1, "RR_hip_joint": -0.1,
             "FL_thigh_joint": 0.8, "FR_thigh_joint": 0.8, "RL_thigh_joint": 1.0, "RR_thigh_joint": 1.0,
             "FL_calf_joint": -1.5, "FR_calf_joint": -1.5, "RL_calf_joint": -1.5, "RR_calf_joint": -1.5}
KE, KD, EFFORT = 25.0, 0.5, 23.5
NCON, NJ = 128, 512

def make_go2_builder(src=GO2_MJCF, kind="mjcf", armature=0.01):
    b = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(b)
    if kind == "mjcf":
        b.add_mjcf(src, floating=True, enable_self_collisions=False, ignore_classes=["visual"])
    else:
        b.add_usd(src, floating=True, enable_self_collisions=False, hide_collision_shapes=False)
    # default pose + PD gains
    for j, lbl in enumerate(b.joint_label):
        name = lbl.split("/")[-1]
        if name in DEFAULT_Q:
            qs, ds = b.joint_q_start[j], b.joint_qd_start[j]
            b.joint_q[qs] = DEFAULT_Q[name]
            b.joint_target_q[qs] = DEFAULT_Q[name]  # coord layout!
            b.joint_target_ke[ds] = KE
            b.joint_target_kd[ds] = KD
            b.joint_target_mode[ds] = int(JointTargetMode.POSITION)
            b.joint_armature[ds] = armature
            b.joint_effort_limit[ds] = EFFORT
    return b

def make_world_builder(go2, n_robots=1, box_size=(1.0, 1.0, 0.8), box_mass=5.0, box_shape="cuboid", base_z=0.34):
    w = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(w)
    ys = {1: [0.0], 2: [-0.45, 0.45], 3: [-0.7, 0.0, 0.7]}[n_robots]
    for i, y in enumerate(ys):
        w.add_builder(go2, xform=wp.transform((-1.1, y, base_z), wp.quat_identity()), label_prefix=f"robot{i}")
    hx, hy, hz = box_size[0] / 2, box_size[1] / 2, box_size[2] / 2
    box = w.add_body(xform=wp.transform((0.6, 0.0, hz + 0.001), wp.quat_identity()), label="box")
    cfg = newton.ModelBuilder.ShapeConfig(mu=0.6)
    vol = box_size[0] * box_size[1] * box_size[2]
    if box_shape == "prism":
        # triangular prism as convex mesh (extruded triangle along y)
        v = np.array([[-hx, -hy, -hz], [hx, -hy, -hz], [0, -hy, hz], [-hx, hy, -hz], [hx, hy, -hz], [0, hy, hz]], np.float32)
        idx = np.array([0,2,1, 3,4,5, 0,1,4, 0,4,3, 1,2,5, 1,5,4, 2,0,3, 2,3,5], np.int32)
        vol = 0.5 * box_size[0] * box_size[2] * box_size[1]
        cfg.density = box_mass / vol
        w.add_shape_convex_hull(box, mesh=newton.Mesh(v, idx), cfg=cfg)
    else:
        cfg.density = box_mass / vol
        w.add_shape_box(box, hx=hx, hy=hy, hz=hz, cfg=cfg)
    return w

def make_scene(n_worlds, n_robots=1, terrain="flat", **kw):
    go2 = make_go2_builder()
    wb = make_world_builder(go2, n_robots, **kw)
    s = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(s)
    if os.environ.get("PROBE_GAP"):
        for k in range(wb.shape_count):
            wb.shape_gap[k] = float(os.environ["PROBE_GAP"])
    s.replicate(wb, n_worlds)
    if terrain == "flat":
        s.add_ground_plane()
    else:
        rng = np.random.default_rng(0)
        nr = nc = 81
        hx = hy = 4.0
        z = rng.uniform(0.0, 0.05, size=(nr, nc)).astype(np.float32)
        z[30:50, 30:50] = 0.0  # keep robot/box spawn area flat-ish
        hf = newton.Heightfield(data=z, nrow=nr, ncol=nc, hx=hx, hy=hy)
        s.add_shape_heightfield(heightfield=hf)
    if os.environ.get("PROBE_GAP"):  # the terrain too, as the product (until stop 18 it kept Newton's 0.1 m)
        s.shape_gap[-1] = float(os.environ["PROBE_GAP"])
    m = s.finalize()
    return m

def make_solver(model, name):
    if name == "mjwarp":
        return newton.solvers.SolverMuJoCo(model, solver="newton", use_mujoco_contacts=True, nconmax=NCON, njmax=NJ)
    if name == "mjwarp_il":
        import os as _os
        R = int(_os.environ.get("PROBE_R", "1"))
        return newton.solvers.SolverMuJoCo(model, solver="newton", use_mujoco_contacts=True, nconmax=48 * R + 16, njmax=160 * R + 32,
                                           iterations=10, ls_iterations=20, cone="pyramidal", impratio=1.0, integrator="implicitfast")
    if name == "mjwarp_nc_il":  # the product's collision configuration (conquer_sim.scene.SolverSettings)
        import os as _os
        R = int(_os.environ.get("PROBE_R", "1"))
        rough = _os.environ.get("PROBE_TERRAIN", "flat") == "rough"
        ncon = (24 * R + 40) * (2 if rough else 1)
        return newton.solvers.SolverMuJoCo(model, solver="newton", use_mujoco_contacts=False, nconmax=ncon, njmax=4 * ncon + 32 * R,
                                           iterations=10, ls_iterations=20, cone="pyramidal", impratio=1.0, integrator="implicitfast")
    if name == "mjwarp_nc":
        return newton.solvers.SolverMuJoCo(model, solver="newton", use_mujoco_contacts=False, nconmax=NCON, njmax=NJ)
    if name == "mjc":
        return newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=True, separate_worlds=False)
    if name == "mjc_sep":
        return newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=True)
    if name == "xpbd":
        return newton.solvers.SolverXPBD(model, iterations=4)
    if name == "featherstone":
        return newton.solvers.SolverFeatherstone(model)
    if name == "semi":
        return newton.solvers.SolverSemiImplicit(model)
    raise ValueError(name)

class Sim:
    def __init__(self, model, solver_name, dt=0.005, substeps=1):
        self.model, self.dt, self.sub = model, dt / substeps, substeps
        self.solver = make_solver(model, solver_name)
        self.name = solver_name
        self.s0, self.s1 = model.state(), model.state()
        self.ctrl = model.control()
        newton.eval_fk(model, model.joint_q, model.joint_qd, self.s0)
        needs_newton_contacts = solver_name not in ("mjwarp", "mjwarp_il", "mjc", "mjc_sep")
        if needs_newton_contacts:
            kw = {}
            if solver_name in ("mjwarp_nc", "mjwarp_nc_il"):
                kw["rigid_contact_max"] = self.solver.get_max_contact_count()
            if solver_name == "mjwarp_nc_il":  # the product keeps every height-field contact (since stop 21)
                kw["reduce_contacts"] = False
            self.pipe = newton.CollisionPipeline(model, **kw)
            self.contacts = self.pipe.contacts()
        else:
            self.pipe, self.contacts = None, None

    def step(self):
        for _ in range(self.sub):
            self.s0.clear_forces()
            if self.pipe is not None:
                self.pipe.collide(self.s0, self.contacts)
            self.solver.step(self.s0, self.s1, self.ctrl, self.contacts, self.dt)
            self.s0, self.s1 = self.s1, self.s0
