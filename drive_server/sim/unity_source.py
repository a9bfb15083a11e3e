"""Numbers read from the Udacity simulator's own Unity project, kept as a checked data file.

    python -m drive_server.sim.unity_source SRC --write    # (re)write drive_server/sim/data/unity_lake.json
    python -m drive_server.sim.unity_source SRC            # check the committed file against SRC

SRC is a clone of https://github.com/udacity/self-driving-car-sim: a plain clone (its files
are read at the pinned commit with ``git show`` when it is a git work tree, else as they are on
disk) or a bare git directory. Scenes and prefabs are Unity YAML text; this module reads them
with a few regular expressions (no YAML library: Unity's ``!u!`` tags and stripped documents
trip most of them). What it reads:

- the lake scene's waypoint circuit (``LakeTrackTraining.unity``, object ``Waypoints``): its
  world position and its children in the order of the ``WaypointCircuit`` component's list
  (the order the waypoint-following car drives), each child's local position;
- the start pose of the training car in that scene (the ``CarWaypointBased`` prefab instance);
- from ``CarWaypointBased.prefab`` (the car whose three cameras make the recordings): the three
  cameras' local pose and field of view, the wheel colliders (position, radius, suspension
  distance, spring, target position), the rigid body's mass, the maximum steer angle and the
  top speed.

The data file (``unity_lake.json``) carries the repository and commit it was read from, so the
numbers can be checked; ``drive_server.sim.track`` (track ``unity_lake``) and
``drive_server.sim.profile`` (the ``unity`` car/camera profile) read it.
"""
from __future__ import annotations

import argparse
import json
import logging
import re
import subprocess
import sys
from pathlib import Path

log = logging.getLogger(__name__)

REPOSITORY = "udacity/self-driving-car-sim"
COMMIT = "7aeb57cf0bae4737b334725bf6641b59de24eecb"
SCENE_PATH = "Assets/1_SelfDrivingCar/Scenes/LakeTrackTraining.unity"
CAR_PREFAB_PATH = "Assets/1_SelfDrivingCar/Prefabs/CarWaypointBased.prefab"
CAR_PREFAB_GUID = "0fb4610dba67fc24cb2a6674fb155fc1"     # CarWaypointBased.prefab.meta
CAR_INSTANCE_NAME = "CarTraining"
DATA_FILE = Path(__file__).with_name("data") / "unity_lake.json"
CAMERA_NAMES = {"center": "Front Camera (Center)", "left": "Front Camera (Left)",
                "right": "Front Camera (Right)"}
WHEEL_NAMES = ("WheelHubFrontLeft", "WheelHubFrontRight", "WheelHubRearLeft", "WheelHubRearRight")

_DOC_RE = re.compile(r"^--- !u!(\d+) &(\d+)[^\n]*\n", re.M)
_VEC_RE = r"\{x: ([-\d.eE]+), y: ([-\d.eE]+), z: ([-\d.eE]+)(?:, w: ([-\d.eE]+))?\}"


class SourceError(ValueError):
    """The Unity source is not where or what it should be."""


def read_source_file(src: str | Path, rel_path: str, commit: str = COMMIT) -> str:
    """The text of rel_path in the clone at src: at `commit` for a git directory (bare or a work
    tree), else the file on disk."""
    src = Path(src)
    if (src / "HEAD").is_file() and (src / "objects").is_dir():
        git = ["git", f"--git-dir={src}"]                     # a bare git directory
    elif (src / ".git").exists():
        git = ["git", "-C", str(src)]
    else:
        path = src / rel_path
        if not path.is_file():
            raise SourceError(f"{path} not found (is {src} a clone of {REPOSITORY}?)")
        return path.read_text(encoding="utf-8")
    try:
        proc = subprocess.run([*git, "show", f"{commit}:{rel_path}"], capture_output=True,
                              text=True, timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SourceError(f"git show {commit[:10]}:{rel_path} in {src} failed: {exc}") from exc
    if proc.returncode != 0:
        raise SourceError(f"git show {commit[:10]}:{rel_path} in {src}: {proc.stderr.strip()[:200]}")
    return proc.stdout


def unity_documents(text: str) -> dict[str, tuple[int, str]]:
    """fileID -> (class id, body) of every document of a Unity YAML file."""
    heads = list(_DOC_RE.finditer(text))
    if not heads:
        raise SourceError("not a Unity YAML file (no '--- !u!' documents)")
    docs = {}
    for k, m in enumerate(heads):
        end = heads[k + 1].start() if k + 1 < len(heads) else len(text)
        docs[m.group(2)] = (int(m.group(1)), text[m.end():end])
    return docs


def _field(body: str, name: str) -> str:
    m = re.search(rf"^\s*{re.escape(name)}: ?(.*)$", body, re.M)
    if m is None:
        raise SourceError(f"field {name} missing")
    return m.group(1).strip()


def _vec(body: str, name: str) -> list[float]:
    m = re.search(rf"{re.escape(name)}: {_VEC_RE}", body)
    if m is None:
        raise SourceError(f"vector {name} missing")
    return [float(v) for v in m.groups() if v is not None]


def _names(docs: dict) -> dict[str, str]:
    """GameObject fileID -> name."""
    out = {}
    for fid, (cls, body) in docs.items():
        m = re.search(r"^  m_Name: (.*)$", body, re.M) if cls == 1 else None
        if m is not None:                  # stripped prefab-instance objects have no name
            out[fid] = m.group(1).strip()
    return out


def _transforms_by_name(docs: dict) -> dict[str, tuple[str, str]]:
    """GameObject name -> (Transform fileID, Transform body) of the non-stripped transforms."""
    names = _names(docs)
    out = {}
    for fid, (cls, body) in docs.items():
        if cls == 4 and "m_GameObject" in body:
            go = re.search(r"m_GameObject: \{fileID: (\d+)", body).group(1)
            if go in names:
                out.setdefault(names[go], (fid, body))
    return out


def lake_waypoints(scene: str) -> dict:
    """The scene's `Waypoints` circuit: parent position and the waypoints in circuit order."""
    docs = unity_documents(scene)
    names = _names(docs)
    tr = _transforms_by_name(docs)
    if "Waypoints" not in tr:
        raise SourceError("no 'Waypoints' object in the scene")
    parent_fid, parent = tr["Waypoints"]
    circuit = None
    for _fid, (cls, body) in docs.items():
        if cls == 114 and "waypointList:" in body and f"circuit: {{fileID: " in body:
            go = re.search(r"m_GameObject: \{fileID: (\d+)", body).group(1)
            if names.get(go) == "Waypoints":
                circuit = body
    if circuit is None:
        raise SourceError("no WaypointCircuit component on 'Waypoints'")
    items = re.findall(r"- \{fileID: (\d+)\}", circuit.split("items:", 1)[1].split("smoothRoute", 1)[0])
    smooth = int(_field(circuit, "smoothRoute"))
    rot = _vec(parent, "m_LocalRotation")
    if [round(v, 6) for v in rot] not in ([0, 0, 0, 1], [-0.0, -0.0, -0.0, 1]):
        raise SourceError(f"'Waypoints' is rotated ({rot}): not handled")
    points = []
    for fid in items:
        cls, body = docs[fid]
        go = re.search(r"m_GameObject: \{fileID: (\d+)", body).group(1)
        father = re.search(r"m_Father: \{fileID: (\d+)", body).group(1)
        if father != parent_fid:
            raise SourceError(f"waypoint {names.get(go)} is not a child of 'Waypoints'")
        points.append({"name": names[go], "local_xyz": _vec(body, "m_LocalPosition")})
    return {"object": "Waypoints", "position_xyz": _vec(parent, "m_LocalPosition"),
            "smooth_route": bool(smooth), "waypoints": points}


def car_start(scene: str) -> dict:
    """World pose of the scene's training car (an instance of CarWaypointBased.prefab)."""
    for m in re.finditer(r"--- !u!1001 &\d+\nPrefab:\n(.*?)(?=^--- )", scene, re.S | re.M):
        body = m.group(1)
        if f"m_ParentPrefab: {{fileID: 100100000, guid: {CAR_PREFAB_GUID}" not in body:
            continue
        mods = dict(re.findall(r"propertyPath: (\S+)\n\s+value: ([^\n]*)\n", body))
        if mods.get("m_Name") != CAR_INSTANCE_NAME:
            continue
        pos = [float(mods[f"m_LocalPosition.{a}"]) for a in "xyz"]
        rot = [float(mods[f"m_LocalRotation.{a}"]) for a in "xyzw"]
        return {"object": CAR_INSTANCE_NAME, "position_xyz": pos, "rotation_xyzw": rot}
    raise SourceError(f"no {CAR_INSTANCE_NAME} instance of CarWaypointBased in the scene")


def car_prefab(prefab: str) -> dict:
    """Cameras, wheel colliders, mass and the CarController's limits of CarWaypointBased."""
    docs = unity_documents(prefab)
    names = _names(docs)
    tr = _transforms_by_name(docs)
    cams = {}
    for key, name in CAMERA_NAMES.items():
        fid, body = tr[name]
        go = re.search(r"m_GameObject: \{fileID: (\d+)", body).group(1)
        cam = [b for c, b in docs.values() if c == 20 and f"m_GameObject: {{fileID: {go}}}" in b]
        if len(cam) != 1:
            raise SourceError(f"camera component of {name} not found")
        cams[key] = {"object": name, "position_xyz": _vec(body, "m_LocalPosition"),
                     "rotation_xyzw": _vec(body, "m_LocalRotation"),
                     "fov_v_deg": float(_field(cam[0], "field of view"))}
    wheels = {}
    for name in WHEEL_NAMES:
        fid, body = tr[name]
        go = re.search(r"m_GameObject: \{fileID: (\d+)", body).group(1)
        wc = [b for c, b in docs.values() if c == 146 and f"m_GameObject: {{fileID: {go}}}" in b]
        if len(wc) != 1:
            raise SourceError(f"wheel collider of {name} not found")
        w = wc[0]
        wheels[name] = {"position_xyz": _vec(body, "m_LocalPosition"),
                        "radius_m": float(_field(w, "m_Radius")),
                        "suspension_distance_m": float(_field(w, "m_SuspensionDistance")),
                        "spring_n_per_m": float(_field(w, "spring")),
                        "target_position": float(_field(w, "targetPosition"))}
    rb = [b for c, b in docs.values() if c == 54]
    ctrl = [b for c, b in docs.values() if c == 114 and "m_MaximumSteerAngle" in b]
    if len(rb) != 1 or len(ctrl) != 1:
        raise SourceError("rigid body or CarController not found")
    c = ctrl[0]
    return {"prefab": CAR_PREFAB_PATH, "cameras": cams, "wheels": wheels,
            "mass_kg": float(_field(rb[0], "m_Mass")),
            "centre_of_mass_offset_xyz": _vec(c, "m_CentreOfMassOffset"),
            "max_steer_angle_deg": float(_field(c, "m_MaximumSteerAngle")),
            "top_speed": float(_field(c, "m_Topspeed")),
            "speed_type": int(_field(c, "m_SpeedType")) if "m_SpeedType" in c else None}


def read_all(src: str | Path, commit: str = COMMIT) -> dict:
    """Everything the data file holds, read from the clone at src."""
    scene = read_source_file(src, SCENE_PATH, commit)
    prefab = read_source_file(src, CAR_PREFAB_PATH, commit)
    return {"source": {"repository": REPOSITORY, "commit": commit, "scene": SCENE_PATH,
                       "car_prefab": CAR_PREFAB_PATH,
                       "made_by": "python -m drive_server.sim.unity_source SRC --write"},
            "circuit": lake_waypoints(scene), "start": car_start(scene), "car": car_prefab(prefab)}


def load(path: str | Path = DATA_FILE) -> dict:
    """The committed data file."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drive_server.sim.unity_source",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("src", help=f"a clone of {REPOSITORY} (work tree or bare git directory)")
    ap.add_argument("--commit", default=COMMIT, help="commit to read (default: the pinned one)")
    ap.add_argument("--write", action="store_true", help="write the data file instead of checking it")
    ap.add_argument("--out", default=str(DATA_FILE))
    args = ap.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(levelname)s %(message)s")
    try:
        data = read_all(args.src, args.commit)
    except (SourceError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(data, indent=1) + "\n"
    out = Path(args.out)
    if args.write:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
        print(f"wrote {out}: {len(data['circuit']['waypoints'])} waypoints from {args.commit[:10]}")
        return 0
    if not out.is_file():
        print(f"error: {out} missing (run with --write)", file=sys.stderr)
        return 2
    if json.loads(out.read_text(encoding="utf-8")) != data:
        print(f"MISMATCH: {out} differs from {args.src} at {args.commit[:10]}", file=sys.stderr)
        return 1
    print(f"OK: {out} matches {args.src} at {args.commit[:10]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
