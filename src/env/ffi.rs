//! The MuJoCo 2.2.2 C binding: the only file in the crate with `unsafe`. It owns the hand-written
//! `extern "C"` declarations, `#[repr(C)]` transcriptions of `mjModel`, `mjData` and the structs they
//! embed (from `/usr/include/mujoco/mjmodel.h` and `mjdata.h` of Debian's `libmujoco-dev` 2.2.2), and the
//! safe owners built on them: [`Model`] (a compiled model) and [`Simulation`] (a model with its `mjData`).
//! Both free their C memory on drop.
//!
//! The structs are only ever read through pointers MuJoCo allocated, never built in Rust. Their field
//! offsets and sizes are checked against the C header by the integration test `env::ffi_layout`, which
//! compiles a C program printing `offsetof`/`sizeof` for every field listed by [`c_layout`]. The build
//! script refuses headers whose `mjVERSION_HEADER` is not 222, and [`Model`] loading checks
//! `mj_version()` at run time. Task logic, perturbations and threading live elsewhere; this file only
//! makes the C API safe to call.

use std::ffi::{CStr, CString, c_char, c_int, c_void};
use std::path::Path;
use std::ptr::NonNull;
use std::sync::Once;

use crate::error::{Error, Result};

/// The MuJoCo version (`mj_version()`, e.g. 222 for 2.2.2) these bindings are written for.
pub const MUJOCO_VERSION: i32 = 222;

// -------------------------------------------------------------------------------------------------
// C structs, transcribed field by field in declaration order (MuJoCo 2.2.2, mjUSEDOUBLE).
// -------------------------------------------------------------------------------------------------

/// Declares a `#[repr(C)]` struct and a table of its field offsets for the layout test.
macro_rules! c_struct {
    ($(#[$meta:meta])* $name:ident { $($field:ident : $ty:ty,)* }) => {
        $(#[$meta])*
        #[repr(C)]
        #[allow(non_snake_case, non_camel_case_types, dead_code)]
        struct $name {
            $($field: $ty,)*
        }
        impl $name {
            const FIELDS: &'static [(&'static str, usize)] =
                &[$((stringify!($field), std::mem::offset_of!($name, $field)),)*];
        }
    };
}

c_struct! {
    /// `mjOption`: physics options.
    mjOption {
        timestep: f64,
        apirate: f64,
        impratio: f64,
        tolerance: f64,
        noslip_tolerance: f64,
        mpr_tolerance: f64,
        gravity: [f64; 3],
        wind: [f64; 3],
        magnetic: [f64; 3],
        density: f64,
        viscosity: f64,
        o_margin: f64,
        o_solref: [f64; 2],
        o_solimp: [f64; 5],
        integrator: c_int,
        collision: c_int,
        cone: c_int,
        jacobian: c_int,
        solver: c_int,
        iterations: c_int,
        noslip_iterations: c_int,
        mpr_iterations: c_int,
        disableflags: c_int,
        enableflags: c_int,
    }
}

/// `mjVisual`: rendering settings only (floats and ints, 560 bytes); kept opaque.
#[repr(C, align(4))]
#[allow(non_camel_case_types, dead_code)]
struct mjVisual {
    bytes: [u8; 560],
}

impl mjVisual {
    const FIELDS: &'static [(&'static str, usize)] = &[];
}

c_struct! {
    /// `mjStatistic`: model statistics.
    mjStatistic {
        meaninertia: f64,
        meanmass: f64,
        meansize: f64,
        extent: f64,
        center: [f64; 3],
    }
}

c_struct! {
    /// `mjModel`: the compiled model.
    mjModel {
        nq: c_int,
        nv: c_int,
        nu: c_int,
        na: c_int,
        nbody: c_int,
        njnt: c_int,
        ngeom: c_int,
        nsite: c_int,
        ncam: c_int,
        nlight: c_int,
        nmesh: c_int,
        nmeshvert: c_int,
        nmeshtexvert: c_int,
        nmeshface: c_int,
        nmeshgraph: c_int,
        nskin: c_int,
        nskinvert: c_int,
        nskintexvert: c_int,
        nskinface: c_int,
        nskinbone: c_int,
        nskinbonevert: c_int,
        nhfield: c_int,
        nhfielddata: c_int,
        ntex: c_int,
        ntexdata: c_int,
        nmat: c_int,
        npair: c_int,
        nexclude: c_int,
        neq: c_int,
        ntendon: c_int,
        nwrap: c_int,
        nsensor: c_int,
        nnumeric: c_int,
        nnumericdata: c_int,
        ntext: c_int,
        ntextdata: c_int,
        ntuple: c_int,
        ntupledata: c_int,
        nkey: c_int,
        nmocap: c_int,
        nuser_body: c_int,
        nuser_jnt: c_int,
        nuser_geom: c_int,
        nuser_site: c_int,
        nuser_cam: c_int,
        nuser_tendon: c_int,
        nuser_actuator: c_int,
        nuser_sensor: c_int,
        nnames: c_int,
        nM: c_int,
        nD: c_int,
        nemax: c_int,
        njmax: c_int,
        nconmax: c_int,
        nstack: c_int,
        nuserdata: c_int,
        nsensordata: c_int,
        nbuffer: c_int,
        opt: mjOption,
        vis: mjVisual,
        stat: mjStatistic,
        buffer: *mut c_void,
        qpos0: *mut f64,
        qpos_spring: *mut f64,
        body_parentid: *mut c_int,
        body_rootid: *mut c_int,
        body_weldid: *mut c_int,
        body_mocapid: *mut c_int,
        body_jntnum: *mut c_int,
        body_jntadr: *mut c_int,
        body_dofnum: *mut c_int,
        body_dofadr: *mut c_int,
        body_geomnum: *mut c_int,
        body_geomadr: *mut c_int,
        body_simple: *mut u8,
        body_sameframe: *mut u8,
        body_pos: *mut f64,
        body_quat: *mut f64,
        body_ipos: *mut f64,
        body_iquat: *mut f64,
        body_mass: *mut f64,
        body_subtreemass: *mut f64,
        body_inertia: *mut f64,
        body_invweight0: *mut f64,
        body_user: *mut f64,
        jnt_type: *mut c_int,
        jnt_qposadr: *mut c_int,
        jnt_dofadr: *mut c_int,
        jnt_bodyid: *mut c_int,
        jnt_group: *mut c_int,
        jnt_limited: *mut u8,
        jnt_solref: *mut f64,
        jnt_solimp: *mut f64,
        jnt_pos: *mut f64,
        jnt_axis: *mut f64,
        jnt_stiffness: *mut f64,
        jnt_range: *mut f64,
        jnt_margin: *mut f64,
        jnt_user: *mut f64,
        dof_bodyid: *mut c_int,
        dof_jntid: *mut c_int,
        dof_parentid: *mut c_int,
        dof_Madr: *mut c_int,
        dof_simplenum: *mut c_int,
        dof_solref: *mut f64,
        dof_solimp: *mut f64,
        dof_frictionloss: *mut f64,
        dof_armature: *mut f64,
        dof_damping: *mut f64,
        dof_invweight0: *mut f64,
        dof_M0: *mut f64,
        geom_type: *mut c_int,
        geom_contype: *mut c_int,
        geom_conaffinity: *mut c_int,
        geom_condim: *mut c_int,
        geom_bodyid: *mut c_int,
        geom_dataid: *mut c_int,
        geom_matid: *mut c_int,
        geom_group: *mut c_int,
        geom_priority: *mut c_int,
        geom_sameframe: *mut u8,
        geom_solmix: *mut f64,
        geom_solref: *mut f64,
        geom_solimp: *mut f64,
        geom_size: *mut f64,
        geom_rbound: *mut f64,
        geom_pos: *mut f64,
        geom_quat: *mut f64,
        geom_friction: *mut f64,
        geom_margin: *mut f64,
        geom_gap: *mut f64,
        geom_fluid: *mut f64,
        geom_user: *mut f64,
        geom_rgba: *mut f32,
        site_type: *mut c_int,
        site_bodyid: *mut c_int,
        site_matid: *mut c_int,
        site_group: *mut c_int,
        site_sameframe: *mut u8,
        site_size: *mut f64,
        site_pos: *mut f64,
        site_quat: *mut f64,
        site_user: *mut f64,
        site_rgba: *mut f32,
        cam_mode: *mut c_int,
        cam_bodyid: *mut c_int,
        cam_targetbodyid: *mut c_int,
        cam_pos: *mut f64,
        cam_quat: *mut f64,
        cam_poscom0: *mut f64,
        cam_pos0: *mut f64,
        cam_mat0: *mut f64,
        cam_fovy: *mut f64,
        cam_ipd: *mut f64,
        cam_user: *mut f64,
        light_mode: *mut c_int,
        light_bodyid: *mut c_int,
        light_targetbodyid: *mut c_int,
        light_directional: *mut u8,
        light_castshadow: *mut u8,
        light_active: *mut u8,
        light_pos: *mut f64,
        light_dir: *mut f64,
        light_poscom0: *mut f64,
        light_pos0: *mut f64,
        light_dir0: *mut f64,
        light_attenuation: *mut f32,
        light_cutoff: *mut f32,
        light_exponent: *mut f32,
        light_ambient: *mut f32,
        light_diffuse: *mut f32,
        light_specular: *mut f32,
        mesh_vertadr: *mut c_int,
        mesh_vertnum: *mut c_int,
        mesh_texcoordadr: *mut c_int,
        mesh_faceadr: *mut c_int,
        mesh_facenum: *mut c_int,
        mesh_graphadr: *mut c_int,
        mesh_vert: *mut f32,
        mesh_normal: *mut f32,
        mesh_texcoord: *mut f32,
        mesh_face: *mut c_int,
        mesh_graph: *mut c_int,
        skin_matid: *mut c_int,
        skin_group: *mut c_int,
        skin_rgba: *mut f32,
        skin_inflate: *mut f32,
        skin_vertadr: *mut c_int,
        skin_vertnum: *mut c_int,
        skin_texcoordadr: *mut c_int,
        skin_faceadr: *mut c_int,
        skin_facenum: *mut c_int,
        skin_boneadr: *mut c_int,
        skin_bonenum: *mut c_int,
        skin_vert: *mut f32,
        skin_texcoord: *mut f32,
        skin_face: *mut c_int,
        skin_bonevertadr: *mut c_int,
        skin_bonevertnum: *mut c_int,
        skin_bonebindpos: *mut f32,
        skin_bonebindquat: *mut f32,
        skin_bonebodyid: *mut c_int,
        skin_bonevertid: *mut c_int,
        skin_bonevertweight: *mut f32,
        hfield_size: *mut f64,
        hfield_nrow: *mut c_int,
        hfield_ncol: *mut c_int,
        hfield_adr: *mut c_int,
        hfield_data: *mut f32,
        tex_type: *mut c_int,
        tex_height: *mut c_int,
        tex_width: *mut c_int,
        tex_adr: *mut c_int,
        tex_rgb: *mut u8,
        mat_texid: *mut c_int,
        mat_texuniform: *mut u8,
        mat_texrepeat: *mut f32,
        mat_emission: *mut f32,
        mat_specular: *mut f32,
        mat_shininess: *mut f32,
        mat_reflectance: *mut f32,
        mat_rgba: *mut f32,
        pair_dim: *mut c_int,
        pair_geom1: *mut c_int,
        pair_geom2: *mut c_int,
        pair_signature: *mut c_int,
        pair_solref: *mut f64,
        pair_solimp: *mut f64,
        pair_margin: *mut f64,
        pair_gap: *mut f64,
        pair_friction: *mut f64,
        exclude_signature: *mut c_int,
        eq_type: *mut c_int,
        eq_obj1id: *mut c_int,
        eq_obj2id: *mut c_int,
        eq_active: *mut u8,
        eq_solref: *mut f64,
        eq_solimp: *mut f64,
        eq_data: *mut f64,
        tendon_adr: *mut c_int,
        tendon_num: *mut c_int,
        tendon_matid: *mut c_int,
        tendon_group: *mut c_int,
        tendon_limited: *mut u8,
        tendon_width: *mut f64,
        tendon_solref_lim: *mut f64,
        tendon_solimp_lim: *mut f64,
        tendon_solref_fri: *mut f64,
        tendon_solimp_fri: *mut f64,
        tendon_range: *mut f64,
        tendon_margin: *mut f64,
        tendon_stiffness: *mut f64,
        tendon_damping: *mut f64,
        tendon_frictionloss: *mut f64,
        tendon_lengthspring: *mut f64,
        tendon_length0: *mut f64,
        tendon_invweight0: *mut f64,
        tendon_user: *mut f64,
        tendon_rgba: *mut f32,
        wrap_type: *mut c_int,
        wrap_objid: *mut c_int,
        wrap_prm: *mut f64,
        actuator_trntype: *mut c_int,
        actuator_dyntype: *mut c_int,
        actuator_gaintype: *mut c_int,
        actuator_biastype: *mut c_int,
        actuator_trnid: *mut c_int,
        actuator_group: *mut c_int,
        actuator_ctrllimited: *mut u8,
        actuator_forcelimited: *mut u8,
        actuator_actlimited: *mut u8,
        actuator_dynprm: *mut f64,
        actuator_gainprm: *mut f64,
        actuator_biasprm: *mut f64,
        actuator_ctrlrange: *mut f64,
        actuator_forcerange: *mut f64,
        actuator_actrange: *mut f64,
        actuator_gear: *mut f64,
        actuator_cranklength: *mut f64,
        actuator_acc0: *mut f64,
        actuator_length0: *mut f64,
        actuator_lengthrange: *mut f64,
        actuator_user: *mut f64,
        sensor_type: *mut c_int,
        sensor_datatype: *mut c_int,
        sensor_needstage: *mut c_int,
        sensor_objtype: *mut c_int,
        sensor_objid: *mut c_int,
        sensor_reftype: *mut c_int,
        sensor_refid: *mut c_int,
        sensor_dim: *mut c_int,
        sensor_adr: *mut c_int,
        sensor_cutoff: *mut f64,
        sensor_noise: *mut f64,
        sensor_user: *mut f64,
        numeric_adr: *mut c_int,
        numeric_size: *mut c_int,
        numeric_data: *mut f64,
        text_adr: *mut c_int,
        text_size: *mut c_int,
        text_data: *mut c_char,
        tuple_adr: *mut c_int,
        tuple_size: *mut c_int,
        tuple_objtype: *mut c_int,
        tuple_objid: *mut c_int,
        tuple_objprm: *mut f64,
        key_time: *mut f64,
        key_qpos: *mut f64,
        key_qvel: *mut f64,
        key_act: *mut f64,
        key_mpos: *mut f64,
        key_mquat: *mut f64,
        key_ctrl: *mut f64,
        name_bodyadr: *mut c_int,
        name_jntadr: *mut c_int,
        name_geomadr: *mut c_int,
        name_siteadr: *mut c_int,
        name_camadr: *mut c_int,
        name_lightadr: *mut c_int,
        name_meshadr: *mut c_int,
        name_skinadr: *mut c_int,
        name_hfieldadr: *mut c_int,
        name_texadr: *mut c_int,
        name_matadr: *mut c_int,
        name_pairadr: *mut c_int,
        name_excludeadr: *mut c_int,
        name_eqadr: *mut c_int,
        name_tendonadr: *mut c_int,
        name_actuatoradr: *mut c_int,
        name_sensoradr: *mut c_int,
        name_numericadr: *mut c_int,
        name_textadr: *mut c_int,
        name_tupleadr: *mut c_int,
        name_keyadr: *mut c_int,
        names: *mut c_char,
    }
}

c_struct! {
    /// `mjWarningStat`.
    mjWarningStat {
        lastinfo: c_int,
        number: c_int,
    }
}

c_struct! {
    /// `mjTimerStat`.
    mjTimerStat {
        duration: f64,
        number: c_int,
    }
}

c_struct! {
    /// `mjSolverStat`.
    mjSolverStat {
        improvement: f64,
        gradient: f64,
        lineslope: f64,
        nactive: c_int,
        nchange: c_int,
        neval: c_int,
        nupdate: c_int,
    }
}

c_struct! {
    /// `mjData`: the simulation state and everything computed from it.
    mjData {
        nstack: c_int,
        nbuffer: c_int,
        pstack: c_int,
        maxuse_stack: c_int,
        maxuse_con: c_int,
        maxuse_efc: c_int,
        warning: [mjWarningStat; 8],
        timer: [mjTimerStat; 13],
        solver: [mjSolverStat; 1000],
        solver_iter: c_int,
        solver_nnz: c_int,
        solver_fwdinv: [f64; 2],
        ne: c_int,
        nf: c_int,
        nefc: c_int,
        ncon: c_int,
        time: f64,
        energy: [f64; 2],
        buffer: *mut c_void,
        stack: *mut f64,
        qpos: *mut f64,
        qvel: *mut f64,
        act: *mut f64,
        qacc_warmstart: *mut f64,
        ctrl: *mut f64,
        qfrc_applied: *mut f64,
        xfrc_applied: *mut f64,
        mocap_pos: *mut f64,
        mocap_quat: *mut f64,
        qacc: *mut f64,
        act_dot: *mut f64,
        userdata: *mut f64,
        sensordata: *mut f64,
        xpos: *mut f64,
        xquat: *mut f64,
        xmat: *mut f64,
        xipos: *mut f64,
        ximat: *mut f64,
        xanchor: *mut f64,
        xaxis: *mut f64,
        geom_xpos: *mut f64,
        geom_xmat: *mut f64,
        site_xpos: *mut f64,
        site_xmat: *mut f64,
        cam_xpos: *mut f64,
        cam_xmat: *mut f64,
        light_xpos: *mut f64,
        light_xdir: *mut f64,
        subtree_com: *mut f64,
        cdof: *mut f64,
        cinert: *mut f64,
        ten_wrapadr: *mut c_int,
        ten_wrapnum: *mut c_int,
        ten_J_rownnz: *mut c_int,
        ten_J_rowadr: *mut c_int,
        ten_J_colind: *mut c_int,
        ten_length: *mut f64,
        ten_J: *mut f64,
        wrap_obj: *mut c_int,
        wrap_xpos: *mut f64,
        actuator_length: *mut f64,
        actuator_moment: *mut f64,
        crb: *mut f64,
        qM: *mut f64,
        qLD: *mut f64,
        qLDiagInv: *mut f64,
        qLDiagSqrtInv: *mut f64,
        contact: *mut c_void,
        efc_type: *mut c_int,
        efc_id: *mut c_int,
        efc_J_rownnz: *mut c_int,
        efc_J_rowadr: *mut c_int,
        efc_J_rowsuper: *mut c_int,
        efc_J_colind: *mut c_int,
        efc_JT_rownnz: *mut c_int,
        efc_JT_rowadr: *mut c_int,
        efc_JT_rowsuper: *mut c_int,
        efc_JT_colind: *mut c_int,
        efc_J: *mut f64,
        efc_JT: *mut f64,
        efc_pos: *mut f64,
        efc_margin: *mut f64,
        efc_frictionloss: *mut f64,
        efc_diagApprox: *mut f64,
        efc_KBIP: *mut f64,
        efc_D: *mut f64,
        efc_R: *mut f64,
        efc_AR_rownnz: *mut c_int,
        efc_AR_rowadr: *mut c_int,
        efc_AR_colind: *mut c_int,
        efc_AR: *mut f64,
        ten_velocity: *mut f64,
        actuator_velocity: *mut f64,
        cvel: *mut f64,
        cdof_dot: *mut f64,
        qfrc_bias: *mut f64,
        qfrc_passive: *mut f64,
        efc_vel: *mut f64,
        efc_aref: *mut f64,
        subtree_linvel: *mut f64,
        subtree_angmom: *mut f64,
        qH: *mut f64,
        qHDiagInv: *mut f64,
        D_rownnz: *mut c_int,
        D_rowadr: *mut c_int,
        D_colind: *mut c_int,
        qDeriv: *mut f64,
        qLU: *mut f64,
        actuator_force: *mut f64,
        qfrc_actuator: *mut f64,
        qfrc_smooth: *mut f64,
        qacc_smooth: *mut f64,
        efc_b: *mut f64,
        efc_force: *mut f64,
        efc_state: *mut c_int,
        qfrc_constraint: *mut f64,
        qfrc_inverse: *mut f64,
        cacc: *mut f64,
        cfrc_int: *mut f64,
        cfrc_ext: *mut f64,
    }
}

c_struct! {
    /// `mjVFS`: the virtual file system `mj_loadXML` reads from before the disk (about 2 MB).
    mjVFS {
        nfile: c_int,
        filename: [[c_char; 1000]; 2000],
        filesize: [c_int; 2000],
        filedata: [*mut c_void; 2000],
    }
}

/// `mjtObj` values used here.
const MJOBJ_BODY: c_int = 1;
const MJOBJ_JOINT: c_int = 3;
const MJOBJ_GEOM: c_int = 5;
const MJOBJ_ACTUATOR: c_int = 18;

#[link(name = "mujoco")]
unsafe extern "C" {
    fn mj_version() -> c_int;
    fn mj_loadXML(filename: *const c_char, vfs: *const mjVFS, error: *mut c_char, error_sz: c_int) -> *mut mjModel;
    fn mj_copyModel(dest: *mut mjModel, src: *const mjModel) -> *mut mjModel;
    fn mj_deleteModel(m: *mut mjModel);
    fn mj_makeData(m: *const mjModel) -> *mut mjData;
    fn mj_deleteData(d: *mut mjData);
    fn mj_resetData(m: *const mjModel, d: *mut mjData);
    fn mj_forward(m: *const mjModel, d: *mut mjData);
    fn mj_step(m: *const mjModel, d: *mut mjData);
    fn mj_id2name(m: *const mjModel, kind: c_int, id: c_int) -> *const c_char;
    fn mj_defaultVFS(vfs: *mut mjVFS);
    fn mj_makeEmptyFileVFS(vfs: *mut mjVFS, filename: *const c_char, filesize: c_int) -> c_int;
    fn mj_deleteVFS(vfs: *mut mjVFS);
    static mut mju_user_warning: Option<unsafe extern "C" fn(*const c_char)>;
    static mut mju_user_error: Option<unsafe extern "C" fn(*const c_char)>;
}

// -------------------------------------------------------------------------------------------------
// Layout table for the test against the C header.
// -------------------------------------------------------------------------------------------------

/// One C struct as Rust lays it out: its C type name, size and field offsets.
#[derive(Debug, Clone)]
pub struct StructLayout {
    /// The C type name (`mjModel`, ...).
    pub name: &'static str,
    /// `size_of` the Rust transcription.
    pub size: usize,
    /// `(field, offset_of)` for every field transcribed by name (empty for opaque structs).
    pub fields: &'static [(&'static str, usize)],
}

/// The layout of every C struct this binding transcribes, for checking against `offsetof`/`sizeof`.
pub fn c_layout() -> Vec<StructLayout> {
    macro_rules! layout {
        ($($t:ident),*) => {
            vec![$(StructLayout { name: stringify!($t), size: std::mem::size_of::<$t>(), fields: $t::FIELDS }),*]
        };
    }
    layout!(mjOption, mjVisual, mjStatistic, mjModel, mjWarningStat, mjTimerStat, mjSolverStat, mjData, mjVFS)
}

/// The directory holding `mujoco/mujoco.h` that the build script found (for the layout test).
pub const MUJOCO_INCLUDE_DIR: &str = env!("RELCE_MUJOCO_INCLUDE_DIR");

// -------------------------------------------------------------------------------------------------
// Library-wide setup.
// -------------------------------------------------------------------------------------------------

/// The linked library's version, `mj_version()` (222 for MuJoCo 2.2.2).
pub fn mujoco_version() -> i32 {
    // SAFETY: `mj_version` takes no arguments and only returns a constant.
    unsafe { mj_version() }
}

/// MuJoCo's default handlers print to stdout and append to `MUJOCO_LOG.TXT` in the working directory;
/// these send the message to stderr instead. Errors stay fatal, as MuJoCo expects (its error handler
/// must not return).
unsafe extern "C" fn on_warning(msg: *const c_char) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "mujoco warning: {}", message_text(msg));
}

unsafe extern "C" fn on_error(msg: *const c_char) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "mujoco fatal error: {}", message_text(msg));
    std::process::abort();
}

fn message_text(msg: *const c_char) -> String {
    if msg.is_null() {
        return String::new();
    }
    // SAFETY: MuJoCo passes its handlers a NUL-terminated message.
    unsafe { CStr::from_ptr(msg) }.to_string_lossy().into_owned()
}

/// Installs the message handlers and checks the library version; done once per process.
fn init_library() -> Result<()> {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // SAFETY: written once, before any other MuJoCo call of this crate (all go through here).
        unsafe {
            mju_user_warning = Some(on_warning);
            mju_user_error = Some(on_error);
        }
    });
    let version = mujoco_version();
    if version != MUJOCO_VERSION {
        return Err(Error::Mujoco(format!(
            "the linked libmujoco reports version {version}, but relce-gpu is built for {MUJOCO_VERSION} \
             (MuJoCo 2.2.2): install the Debian package `libmujoco-dev` 2.2.2 and rebuild"
        )));
    }
    Ok(())
}

// -------------------------------------------------------------------------------------------------
// Model
// -------------------------------------------------------------------------------------------------

/// Integrator of a model (`mjtIntegrator`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Integrator {
    /// Semi-implicit Euler (`mjINT_EULER`).
    #[serde(rename = "Euler")]
    Euler,
    /// 4th-order Runge-Kutta (`mjINT_RK4`).
    #[serde(rename = "RK4")]
    Rk4,
    /// Implicit in velocity (`mjINT_IMPLICIT`).
    #[serde(rename = "implicit")]
    Implicit,
}

impl std::fmt::Display for Integrator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Integrator::Euler => "Euler",
            Integrator::Rk4 => "RK4",
            Integrator::Implicit => "implicit",
        })
    }
}

/// A compiled MuJoCo model (`mjModel`). Parameters that relce-gpu perturbs are exposed as slices.
pub struct Model {
    ptr: NonNull<mjModel>,
}

// SAFETY: an mjModel is plain memory owned by this value; MuJoCo keeps no thread-local state tied to it.
unsafe impl Send for Model {}
// SAFETY: shared access only reads (every `&self` method and every `const mjModel*` MuJoCo call).
unsafe impl Sync for Model {}

impl Drop for Model {
    fn drop(&mut self) {
        // SAFETY: the pointer came from mj_loadXML/mj_copyModel and is freed only here.
        unsafe { mj_deleteModel(self.ptr.as_ptr()) }
    }
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model").field("nq", &self.nq()).field("nv", &self.nv()).field("nu", &self.nu()).finish()
    }
}

/// Size of the buffer MuJoCo writes compile errors into.
const ERROR_LEN: usize = 1000;

fn c_path(path: &Path) -> Result<CString> {
    CString::new(path.as_os_str().as_encoded_bytes())
        .map_err(|_| Error::Model { path: path.to_path_buf(), detail: "path contains a NUL byte".into() })
}

fn error_text(buf: &[c_char]) -> String {
    let bytes: Vec<u8> = buf.iter().take_while(|&&c| c != 0).map(|&c| c as u8).collect();
    let text = String::from_utf8_lossy(&bytes);
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

impl Model {
    /// Loads and compiles an MJCF file. A missing file or an XML/compile error gives [`Error::Model`]
    /// with MuJoCo's own message.
    pub fn from_xml_file(path: &Path) -> Result<Model> {
        init_library()?;
        if !path.is_file() {
            return Err(Error::Model { path: path.to_path_buf(), detail: "model file not found".into() });
        }
        let name = c_path(path)?;
        let mut err = [0 as c_char; ERROR_LEN];
        // SAFETY: `name` is NUL-terminated, `err` has ERROR_LEN bytes, a null VFS means "disk only".
        let raw = unsafe { mj_loadXML(name.as_ptr(), std::ptr::null(), err.as_mut_ptr(), ERROR_LEN as c_int) };
        NonNull::new(raw)
            .map(|ptr| Model { ptr })
            .ok_or_else(|| Error::Model {
                path: path.to_path_buf(),
                detail: format!("MuJoCo could not load it: {}", error_text(&err)),
            })?
            .checked(path)
    }

    /// Compiles MJCF text held in memory (through MuJoCo's virtual file system). `path` names the model
    /// in errors and is the VFS file name; no file is read or written.
    pub fn from_xml_str(xml: &str, path: &Path) -> Result<Model> {
        init_library()?;
        let model_err = |detail: String| Error::Model { path: path.to_path_buf(), detail };
        let file_name =
            path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model.xml".into());
        let name = CString::new(file_name).map_err(|_| model_err("file name contains a NUL byte".into()))?;
        let len = c_int::try_from(xml.len()).map_err(|_| model_err("MJCF text too large".into()))?;
        let mut vfs = Box::<mjVFS>::new_uninit();
        let mut err = [0 as c_char; ERROR_LEN];
        // SAFETY: mj_defaultVFS initialises the whole struct (it is plain data); the file slot made by
        // mj_makeEmptyFileVFS has `len` bytes, filled from `xml` before loading; mj_deleteVFS frees it.
        let raw = unsafe {
            mj_defaultVFS(vfs.as_mut_ptr());
            let mut vfs = vfs.assume_init();
            let slot = mj_makeEmptyFileVFS(&mut *vfs, name.as_ptr(), len);
            if slot != 0 {
                mj_deleteVFS(&mut *vfs);
                return Err(model_err(format!("MuJoCo's virtual file system refused the model (code {slot})")));
            }
            let index = (vfs.nfile - 1) as usize;
            std::ptr::copy_nonoverlapping(xml.as_ptr(), vfs.filedata[index] as *mut u8, xml.len());
            let raw = mj_loadXML(name.as_ptr(), &*vfs, err.as_mut_ptr(), ERROR_LEN as c_int);
            mj_deleteVFS(&mut *vfs);
            raw
        };
        NonNull::new(raw)
            .map(|ptr| Model { ptr })
            .ok_or_else(|| model_err(format!("MuJoCo could not load it: {}", error_text(&err))))?
            .checked(path)
    }

    /// Refuses values MuJoCo compiles without complaint but that no simulation survives: a timestep
    /// that is 0, negative or NaN (steps would not advance time, or fill the state with NaN), and
    /// non-finite physics options, masses, damping or frictions. Named by their MJCF attribute.
    fn checked(self, path: &Path) -> Result<Model> {
        let bad = |detail: String| Err(Error::Model { path: path.to_path_buf(), detail });
        let opt = &self.raw().opt;
        if !(opt.timestep.is_finite() && opt.timestep > 0.0) {
            return bad(format!(
                "<option timestep=\"{}\">: expected a finite number of seconds > 0 (the shipped models use 0.002 to 0.02)",
                opt.timestep
            ));
        }
        let vectors = [("gravity", &opt.gravity), ("wind", &opt.wind), ("magnetic", &opt.magnetic)];
        if let Some((name, v)) = vectors.iter().find(|(_, v)| v.iter().any(|x| !x.is_finite())) {
            return bad(format!("<option {name}=\"{} {} {}\">: expected finite numbers", v[0], v[1], v[2]));
        }
        let scalars = [("density", opt.density), ("viscosity", opt.viscosity), ("impratio", opt.impratio)];
        if let Some((name, x)) = scalars.iter().find(|(_, x)| !(x.is_finite() && *x >= 0.0)) {
            return bad(format!("<option {name}=\"{x}\">: expected a finite number ≥ 0"));
        }
        let finite = |values: &[f64], per: usize| values.iter().position(|x| !x.is_finite()).map(|i| i / per);
        if let Some(i) = finite(self.body_mass(), 1) {
            return bad(format!(
                "body `{}`: mass {}: expected a finite number",
                self.body_name(i),
                self.body_mass()[i]
            ));
        }
        if let Some(i) = finite(self.dof_damping(), 1) {
            return bad(format!("dof {i}: damping {}: expected a finite number", self.dof_damping()[i]));
        }
        if let Some(i) = finite(self.geom_friction(), 3) {
            return bad(format!("geom `{}`: friction: expected finite numbers", self.geom_name(i)));
        }
        Ok(self)
    }

    /// A deep copy (`mj_copyModel`).
    pub fn try_clone(&self) -> Result<Model> {
        // SAFETY: a null destination asks MuJoCo to allocate; the source is a valid model.
        let raw = unsafe { mj_copyModel(std::ptr::null_mut(), self.ptr.as_ptr()) };
        NonNull::new(raw)
            .map(|ptr| Model { ptr })
            .ok_or_else(|| Error::Mujoco("mj_copyModel failed (out of memory?)".into()))
    }

    fn raw(&self) -> &mjModel {
        // SAFETY: the pointer is valid for the lifetime of `self`.
        unsafe { self.ptr.as_ref() }
    }

    /// Number of generalised coordinates (`nq`).
    pub fn nq(&self) -> usize {
        self.raw().nq as usize
    }
    /// Number of degrees of freedom (`nv`).
    pub fn nv(&self) -> usize {
        self.raw().nv as usize
    }
    /// Number of actuators (`nu`).
    pub fn nu(&self) -> usize {
        self.raw().nu as usize
    }
    /// Number of bodies, including the world body 0 (`nbody`).
    pub fn nbody(&self) -> usize {
        self.raw().nbody as usize
    }
    /// Number of joints (`njnt`).
    pub fn njnt(&self) -> usize {
        self.raw().njnt as usize
    }
    /// Number of geoms (`ngeom`).
    pub fn ngeom(&self) -> usize {
        self.raw().ngeom as usize
    }
    /// Simulation timestep in seconds (`opt.timestep`).
    pub fn timestep(&self) -> f64 {
        self.raw().opt.timestep
    }
    /// The integrator (`opt.integrator`).
    pub fn integrator(&self) -> Integrator {
        match self.raw().opt.integrator {
            0 => Integrator::Euler,
            1 => Integrator::Rk4,
            _ => Integrator::Implicit,
        }
    }

    /// Default pose (`qpos0`, nq).
    pub fn qpos0(&self) -> &[f64] {
        view(self.raw().qpos0, self.nq())
    }
    /// Body masses (`body_mass`, nbody).
    pub fn body_mass(&self) -> &[f64] {
        view(self.raw().body_mass, self.nbody())
    }
    /// Body masses, writable.
    pub fn body_mass_mut(&mut self) -> &mut [f64] {
        let n = self.nbody();
        view_mut(self.raw().body_mass, n)
    }
    /// Diagonal body inertias (`body_inertia`, nbody × 3, row-major).
    pub fn body_inertia(&self) -> &[f64] {
        view(self.raw().body_inertia, self.nbody() * 3)
    }
    /// Diagonal body inertias, writable.
    pub fn body_inertia_mut(&mut self) -> &mut [f64] {
        let n = self.nbody() * 3;
        view_mut(self.raw().body_inertia, n)
    }
    /// Dof damping (`dof_damping`, nv).
    pub fn dof_damping(&self) -> &[f64] {
        view(self.raw().dof_damping, self.nv())
    }
    /// Dof damping, writable.
    pub fn dof_damping_mut(&mut self) -> &mut [f64] {
        let n = self.nv();
        view_mut(self.raw().dof_damping, n)
    }
    /// Dof armature (`dof_armature`, nv).
    pub fn dof_armature(&self) -> &[f64] {
        view(self.raw().dof_armature, self.nv())
    }
    /// Geom frictions (`geom_friction`, ngeom × 3: sliding, torsional, rolling).
    pub fn geom_friction(&self) -> &[f64] {
        view(self.raw().geom_friction, self.ngeom() * 3)
    }
    /// Geom frictions, writable.
    pub fn geom_friction_mut(&mut self) -> &mut [f64] {
        let n = self.ngeom() * 3;
        view_mut(self.raw().geom_friction, n)
    }
    /// Geom size parameters (`geom_size`, ngeom × 3; capsule: radius, half-length).
    pub fn geom_size(&self) -> &[f64] {
        view(self.raw().geom_size, self.ngeom() * 3)
    }
    /// Geom positions in their body frame (`geom_pos`, ngeom × 3).
    pub fn geom_pos(&self) -> &[f64] {
        view(self.raw().geom_pos, self.ngeom() * 3)
    }
    /// Joint limits (`jnt_range`, njnt × 2).
    pub fn jnt_range(&self) -> &[f64] {
        view(self.raw().jnt_range, self.njnt() * 2)
    }
    /// Actuator control ranges (`actuator_ctrlrange`, nu × 2).
    pub fn actuator_ctrlrange(&self) -> &[f64] {
        view(self.raw().actuator_ctrlrange, self.nu() * 2)
    }
    /// Whether each actuator's control is clamped to its range (`actuator_ctrllimited`, nu).
    pub fn actuator_ctrllimited(&self) -> &[u8] {
        view(self.raw().actuator_ctrllimited, self.nu())
    }
    /// Actuator gears (`actuator_gear`, nu × 6).
    pub fn actuator_gear(&self) -> &[f64] {
        view(self.raw().actuator_gear, self.nu() * 6)
    }

    fn name(&self, kind: c_int, id: usize) -> String {
        // SAFETY: mj_id2name returns null or a NUL-terminated string inside the model's name buffer.
        let ptr = unsafe { mj_id2name(self.ptr.as_ptr(), kind, id as c_int) };
        if ptr.is_null() {
            return String::new();
        }
        // SAFETY: non-null and NUL-terminated (see above); copied before `self` can change.
        unsafe { CStr::from_ptr(ptr) }.to_string_lossy().into_owned()
    }
    /// Name of body `id` ("" when unnamed or out of range).
    pub fn body_name(&self, id: usize) -> String {
        self.name(MJOBJ_BODY, id)
    }
    /// Name of joint `id`.
    pub fn joint_name(&self, id: usize) -> String {
        self.name(MJOBJ_JOINT, id)
    }
    /// Name of geom `id`.
    pub fn geom_name(&self, id: usize) -> String {
        self.name(MJOBJ_GEOM, id)
    }
    /// Name of actuator `id`.
    pub fn actuator_name(&self, id: usize) -> String {
        self.name(MJOBJ_ACTUATOR, id)
    }
}

/// A read-only slice over `len` elements MuJoCo allocated (empty when `len` is 0, where the pointer may be null).
fn view<'a, T>(ptr: *const T, len: usize) -> &'a [T] {
    if len == 0 || ptr.is_null() {
        return &[];
    }
    // SAFETY: MuJoCo allocates each array with exactly the size its header comment gives (the callers
    // pass that size); the caller ties the lifetime to the owning Model/Simulation.
    unsafe { std::slice::from_raw_parts(ptr, len) }
}

fn view_mut<'a, T>(ptr: *mut T, len: usize) -> &'a mut [T] {
    if len == 0 || ptr.is_null() {
        return &mut [];
    }
    // SAFETY: as `view`; callers hold `&mut` of the owner, so no other slice of this array is alive.
    unsafe { std::slice::from_raw_parts_mut(ptr, len) }
}

// -------------------------------------------------------------------------------------------------
// Simulation: a model and the mjData made for it, kept together so that they cannot be mismatched.
// -------------------------------------------------------------------------------------------------

/// A model with its simulation state (`mjData`). The pair is inseparable: an `mjData` is sized for the
/// model it was made from, so the model can be modified in place (masses, damping, friction) but not
/// swapped for another.
pub struct Simulation {
    model: Model,
    data: NonNull<mjData>,
}

// SAFETY: the mjData is plain memory owned by this value, used from one thread at a time (`&mut self`).
unsafe impl Send for Simulation {}
// SAFETY: `&self` methods only read.
unsafe impl Sync for Simulation {}

impl Drop for Simulation {
    fn drop(&mut self) {
        // SAFETY: made by mj_makeData in `new`, freed only here (the model is freed after, by its own Drop).
        unsafe { mj_deleteData(self.data.as_ptr()) }
    }
}

impl std::fmt::Debug for Simulation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulation").field("model", &self.model).field("time", &self.time()).finish()
    }
}

impl Simulation {
    /// Makes the `mjData` for `model` (in its default state: `qpos0`, zero velocity).
    pub fn new(model: Model) -> Result<Simulation> {
        // SAFETY: the model is valid; a null result means allocation failed.
        let raw = unsafe { mj_makeData(model.ptr.as_ptr()) };
        let data = NonNull::new(raw).ok_or_else(|| Error::Mujoco("mj_makeData failed (out of memory?)".into()))?;
        Ok(Simulation { model, data })
    }

    /// The model (read-only; use the `*_mut` methods here to change parameters).
    pub fn model(&self) -> &Model {
        &self.model
    }
    /// Body masses of the model, writable.
    pub fn body_mass_mut(&mut self) -> &mut [f64] {
        self.model.body_mass_mut()
    }
    /// Diagonal body inertias of the model, writable.
    pub fn body_inertia_mut(&mut self) -> &mut [f64] {
        self.model.body_inertia_mut()
    }
    /// Dof damping of the model, writable.
    pub fn dof_damping_mut(&mut self) -> &mut [f64] {
        self.model.dof_damping_mut()
    }
    /// Geom frictions of the model, writable.
    pub fn geom_friction_mut(&mut self) -> &mut [f64] {
        self.model.geom_friction_mut()
    }

    fn raw(&self) -> &mjData {
        // SAFETY: valid for the lifetime of `self`.
        unsafe { self.data.as_ref() }
    }

    /// `mj_resetData`: time 0, `qpos0`, zero velocity, zero controls and warm start.
    pub fn reset(&mut self) {
        // SAFETY: data was made for this model.
        unsafe { mj_resetData(self.model.ptr.as_ptr(), self.data.as_ptr()) }
    }
    /// Puts back every state variable `mj_resetData` resets — time 0, `qpos0`, zero `qvel`, `act`,
    /// `ctrl`, `qacc_warmstart`, `qfrc_applied`, `xfrc_applied` and `userdata` — without clearing the rest
    /// of the ~3 MB `mjData` arena (constraint scratch sized by `njmax`), which the next `mj_forward`
    /// recomputes from these. About 100× cheaper than `mj_resetData` (~130 µs here, 8 hopper steps); the
    /// test `env::tasks::state_reset_gives_the_same_trajectories_as_mj_reset_data` checks that the
    /// trajectories are bit-identical. Models with mocap bodies fall back to `mj_resetData`.
    pub fn reset_state(&mut self) {
        if self.model.raw().nmocap > 0 {
            self.reset();
            return;
        }
        let m = self.model.raw();
        let (nq, nv, na, nu) = (m.nq as usize, m.nv as usize, m.na as usize, m.nu as usize);
        let (nbody, nuser) = (m.nbody as usize, m.nuserdata as usize);
        let qpos0 = m.qpos0;
        let d = self.raw();
        view_mut(d.qpos, nq).copy_from_slice(view(qpos0, nq));
        for (ptr, len) in [
            (d.qvel, nv),
            (d.act, na),
            (d.qacc_warmstart, nv),
            (d.ctrl, nu),
            (d.qfrc_applied, nv),
            (d.xfrc_applied, nbody * 6),
            (d.userdata, nuser),
        ] {
            view_mut(ptr, len).fill(0.0);
        }
        // SAFETY: `time` is a plain field of the mjData this value owns (`&mut self`).
        unsafe { (*self.data.as_ptr()).time = 0.0 };
    }
    /// `mj_forward`: recomputes everything derived from the state, without advancing time.
    pub fn forward(&mut self) {
        // SAFETY: data was made for this model.
        unsafe { mj_forward(self.model.ptr.as_ptr(), self.data.as_ptr()) }
    }
    /// `mj_step`: advances the simulation by one timestep.
    pub fn step(&mut self) {
        // SAFETY: data was made for this model.
        unsafe { mj_step(self.model.ptr.as_ptr(), self.data.as_ptr()) }
    }

    /// Simulation time in seconds.
    pub fn time(&self) -> f64 {
        self.raw().time
    }
    /// Positions (`qpos`, nq).
    pub fn qpos(&self) -> &[f64] {
        view(self.raw().qpos, self.model.nq())
    }
    /// Positions, writable.
    pub fn qpos_mut(&mut self) -> &mut [f64] {
        view_mut(self.raw().qpos, self.model.nq())
    }
    /// Velocities (`qvel`, nv).
    pub fn qvel(&self) -> &[f64] {
        view(self.raw().qvel, self.model.nv())
    }
    /// Velocities, writable.
    pub fn qvel_mut(&mut self) -> &mut [f64] {
        view_mut(self.raw().qvel, self.model.nv())
    }
    /// Controls (`ctrl`, nu).
    pub fn ctrl(&self) -> &[f64] {
        view(self.raw().ctrl, self.model.nu())
    }
    /// Controls, writable.
    pub fn ctrl_mut(&mut self) -> &mut [f64] {
        view_mut(self.raw().ctrl, self.model.nu())
    }
    /// Size of the `mjData` arena in bytes (`nbuffer`; `mj_resetData` clears all of it).
    pub fn data_bytes(&self) -> usize {
        self.raw().nbuffer as usize
    }
    /// Number of contacts found by the last collision pass (`ncon`).
    pub fn ncon(&self) -> usize {
        self.raw().ncon as usize
    }
    /// How many times MuJoCo flagged a bad (non-finite or huge) `qacc` and reset the state itself.
    pub fn bad_qacc_warnings(&self) -> u32 {
        self.raw().warning[6].number as u32
    }
    /// Cartesian geom centres (`geom_xpos`, ngeom × 3), as of the last `forward`/`step`.
    pub fn geom_xpos(&self) -> &[f64] {
        view(self.raw().geom_xpos, self.model.ngeom() * 3)
    }
}
