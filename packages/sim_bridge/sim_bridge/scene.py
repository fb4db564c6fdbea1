"""What every task's MJCF shares: Euler physics without contacts, a white flat-lit scene of
the camera's size, and the ``front`` camera looking along +y (image right = +x, up = +z)."""

from __future__ import annotations


def header(name: str, timestep: float, gravity: float, image_size: int) -> str:
    """The MJCF from ``<mujoco>`` up to, not including, ``<worldbody>``."""
    return f"""
<mujoco model="{name}">
  <option timestep="{timestep}" gravity="0 0 {-gravity}" integrator="Euler">
    <flag contact="disable" energy="disable"/>
  </option>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <headlight ambient="0.6 0.6 0.6" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <rgba haze="1 1 1 1"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="1 1 1" rgb2="1 1 1"
             width="8" height="8"/>
  </asset>"""


def world(camera_distance: float) -> str:
    """The opening ``<worldbody>`` with the ``front`` camera ``camera_distance`` metres in front
    of the origin (45 degree field of view)."""
    return f"""
  <worldbody>
    <camera name="front" pos="0 -{camera_distance} 0" xyaxes="1 0 0 0 0 1" fovy="45"/>"""
