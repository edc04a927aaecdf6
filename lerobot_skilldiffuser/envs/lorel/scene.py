"""The LOReL Sawyer tabletop as MJCF for MuJoCo 3, built from facts gathered from the LOReL paper and code.

The scene XML below is ours. It includes, from the installed `metaworld` package (MIT), the
asset/default files and the Sawyer, drawer and faucet bodies, then patches them with
`mujoco.MjSpec` where LOReL differs from Meta-World v3 (base and hand position, pad solimp,
drawer damping, faucet handle material). Meshes and textures are read from the package at run
time; nothing is copied.
"""

from pathlib import Path

import metaworld
import mujoco

from .data_format import TIMESTEP_S

ASSETS_DIR = Path(metaworld.__file__).parent / "assets"
# Setting meshdir/texturedir here makes the included files' "../objects/..." paths resolve.
SAWYER_XYZ_DIR = ASSETS_DIR / "sawyer_xyz"
OBJECTS_DIR = ASSETS_DIR / "objects" / "assets"

CAMERA = "cam0"
HAND_BODY = "hand"
MOCAP_BODY = "mocap"
# LOReL: LOReL's robot base and hand offsets (Meta-World v3: (0, 0, 0) and 0.12).
ROBOT_BASE_POS = (0.0, -0.2, -0.3)
HAND_POS = (0.0, 0.0, 0.05)
# LOReL: LOReL's gripper pad solimp (Meta-World v3: (0.95, 0.99, 0.01)).
PAD_SOLIMP = (0.9, 0.9, 0.01, 0.5, 2.0)
PAD_GEOMS = ("rightpad_geom", "leftpad_geom")
# LOReL: drawer slide damping 20 (Meta-World v3: 2).
DRAWER_JOINT = "goal_slidey"
DRAWER_DAMPING = 20.0
# LOReL: white faucet handle, and two Meta-World sites LOReL does not show.
FAUCET_HANDLE_MATERIAL = "faucet_white"
FAUCET_HIDDEN_SITES = ("handleStartClose", "handleStartOpen")

_SCENE_XML = """
<mujoco model="lorel_sawyer">
  <compiler angle="radian" inertiafromgeom="auto" inertiagrouprange="4 5"
            meshdir="{assets}" texturedir="{assets}"/>
  <option timestep="{timestep}" solver="Newton" iterations="50" tolerance="1e-10"
          jacobian="dense" cone="elliptic"/>
  <size nconmax="200"/>
  <visual>
    <map znear="0.1"/>
    <quality shadowsize="4096" offsamples="4"/>
    <headlight ambient="0.4 0.4 0.4"/>
  </visual>

  <include file="{objects}/xyz_base_dependencies.xml"/>
  <include file="{objects}/coffeemachine_dependencies.xml"/>
  <include file="{objects}/drawer_dependencies.xml"/>
  <include file="{objects}/faucet_dependencies.xml"/>
  <include file="{objects}/block_dependencies.xml"/>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" width="32" height="32"
             rgb1="0.5 0.495 0.48" rgb2="0.5 0.495 0.48"/>
    <texture name="wood" type="cube" file="../textures/wood2.png"/>
    <material name="table_wood" texture="wood" shininess="0.3" specular="0.5"/>
    <texture name="floor" type="2d" file="../textures/floor2.png"/>
    <material name="floor" texture="floor" texrepeat="12 12" shininess="0.3" specular="0.5"
              reflectance="0.2"/>
    <mesh name="tablebody" file="../objects/meshes/table/tablebody.stl"/>
  </asset>

  <worldbody>
    <light directional="true" diffuse="0.3 0.3 0.3" specular="0.3 0.3 0.3"
           pos="-1 -1 1" dir="1 1 -1" castshadow="false"/>
    <light directional="true" diffuse="0.3 0.3 0.3" specular="0.3 0.3 0.3"
           pos="1 -1 1" dir="-1 1 -1" castshadow="true"/>
    <light directional="true" diffuse="0.3 0.3 0.3" specular="0.3 0.3 0.3"
           pos="0 1 1" dir="0 -1 -1" castshadow="false"/>
    <camera name="cam0" mode="fixed" pos="-0.45 0.95 0.45" fovy="45"
            xyaxes="-0.7071 -0.7071 0 0.4757 -0.4757 0.7399"/>

    <geom name="floor" type="plane" pos="0 0 -0.913" size="4 4 0.1" material="floor"
          contype="1" conaffinity="1" condim="3"/>
    <body name="tablelink" pos="0 0.6 0">
      <geom type="box" size="0.7 0.4 0.027" pos="0 0 -0.027" material="table_wood"
            group="1" contype="0" conaffinity="0"/>
      <geom type="mesh" mesh="tablebody" pos="0 0 -0.65" material="table_wood"
            group="1" contype="0" conaffinity="0"/>
      <geom name="table_collision" type="box" size="0.7 0.4 0.46" pos="0 0 -0.46"
            group="4" contype="0" conaffinity="1" rgba="0 0 0 0"/>
    </body>

    <include file="{objects}/xyz_base.xml"/>

    <body name="goal" pos="-0.1 0.6 0">
      <geom class="block_base" type="mesh" mesh="block" pos="0 0 -0.02" material="block_red"
            contype="1" conaffinity="1"/>
    </body>

    {white_mug}
    {black_mug}

    <body name="faucetBase" pos="-0.05 0.8 0">
      <include file="{objects}/faucet.xml"/>
    </body>
    <body name="drawer" pos="0.3 0.6 0" quat="0.707 0 0 -0.707">
      <include file="{objects}/drawer.xml"/>
    </body>
  </worldbody>

  <equality>
    <weld body1="mocap" body2="hand" solref="0.02 1" relpose="0 0 0 1 0 0 0" torquescale="1"/>
  </equality>
  <actuator>
    <position joint="r_close" kp="400" ctrllimited="true" ctrlrange="-1 1"/>
    <position joint="l_close" kp="400" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""

# LOReL: a mug body at the world origin on two unlimited world-axis slides
# (damping 200, no range: a written range would switch the limit on), a 10 kg body cylinder and
# a 1 kg vertical handle cylinder, visual mug and handle meshes (handle not rotated).
_MUG_XML = """
    <body name="{name}_root">
      <joint name="{name}_x" type="slide" axis="1 0 0" limited="false" damping="200" armature="0"/>
      <joint name="{name}_y" type="slide" axis="0 1 0" limited="false" damping="200" armature="0"/>
      <body name="{name}" childclass="cm_base">
        <geom mesh="mug" pos="0 0 0.034" material="{material}"/>
        <geom mesh="handle" pos="0.039 0 0.047" material="{material}"/>
        <geom class="cm_col" type="cylinder" size="0.028 0.032" pos="0 0 0.035" mass="10"
              friction="1 0.005 0.0001"/>
        <geom class="cm_col" type="cylinder" size="0.02 0.005" pos="0.034 0 0.042" mass="1"
              friction="1 0.005 0.0001"/>
      </body>
    </body>
"""


def scene_xml() -> str:
    """The scene MJCF before the MjSpec patches, with asset paths of the installed metaworld."""
    return _SCENE_XML.format(
        assets=SAWYER_XYZ_DIR,
        objects=OBJECTS_DIR,
        timestep=TIMESTEP_S,
        white_mug=_MUG_XML.format(name="mug", material="cmwhite"),
        black_mug=_MUG_XML.format(name="mug2", material="cmblack"),
    )


def build_spec() -> mujoco.MjSpec:
    """The LOReL scene as an MjSpec, with LOReL's changes to the Meta-World bodies applied."""
    spec = mujoco.MjSpec.from_string(scene_xml())
    spec.body("base").pos = ROBOT_BASE_POS
    spec.body(HAND_BODY).pos = HAND_POS
    for name in PAD_GEOMS:
        spec.geom(name).solimp = PAD_SOLIMP
    spec.joint(DRAWER_JOINT).damping[:] = DRAWER_DAMPING
    for geom in spec.body("faucet_link2").geoms:
        if geom.material == "faucet_red":
            geom.material = FAUCET_HANDLE_MATERIAL
    for name in FAUCET_HIDDEN_SITES:
        spec.site(name).rgba = (0.0, 0.0, 0.0, 0.0)
    return spec


def build_model(fast_rendering: bool = False) -> mujoco.MjModel:
    """Compile the scene; `fast_rendering` turns the shadow map and multisampling off."""
    model = build_spec().compile()
    if fast_rendering:
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
    return model
