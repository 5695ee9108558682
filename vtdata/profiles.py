"""Recording profiles (``schemas/profiles/*.json``): which topic and message type carries which role.

``detect`` matches a recording's topics to roles by message type when no profile (or a profile whose
topic names differ) is given, and fails with the topics found and what was expected. A role marked
``hinted_only`` (``actions``: its type, JointState, is also the joints') takes a topic other than the
profile's only when the topic's name matches its hints, so a second joint-state topic of a glove
recording is never taken for commands.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from pathlib import Path

from vtdata.contract import load_json, schemas_dir, validator
from vtdata.rosmsg import normalize_type

_EXTRA_CAMERA = re.compile(r"camera_(?!info$)([a-z][a-z0-9]*)")

TOPIC_RULE = ("names separated by single '/', the leading '/' optional (ROS1 relative names have none), "
              "no whitespace, control characters or empty names such as '//' or a trailing '/'")
"""What ``schemas/profile.schema.json`` allows as a role's topic, in words (its refusals say it)."""


def extra_camera(role: str) -> str | None:
    """The camera's name of a ``camera_<name>`` role (a camera beside the frame clock), else None.
    ``camera_info`` is the clock camera's intrinsics, never a camera (the schema reserves the name)."""
    m = _EXTRA_CAMERA.fullmatch(role)
    return m.group(1) if m else None


@dataclass(frozen=True)
class Role:
    name: str
    required: bool
    topic: str
    types: tuple[str, ...]
    hints: str
    hinted_only: bool = False
    fields: tuple[str, ...] = ()
    """Tactile: the message fields (dotted paths) that give the sensors' values; empty: its raw/data array."""

    def accepts(self, msgtype: str) -> bool:
        return normalize_type(msgtype) in {normalize_type(t) for t in self.types}


@dataclass(frozen=True)
class Profile:
    name: str
    ros_version: int
    roles: dict[str, Role]
    segmentation_labels: dict[str, int]
    layout: str = "glove20"
    """The tactile layout of the stores made with this profile (``schemas/layouts``); ``none``: no tactile."""
    frame_rate: float | None = None
    """Without a camera role: frames at this rate over the touch stream (None: one per touch message)."""

    @property
    def has_camera(self) -> bool:
        """Whether the frame clock is a camera (else the touch stream: a store without images)."""
        return "camera" in self.roles

    def topic(self, role: str) -> str:
        return self.roles[role].topic


class ProfileMismatch(ValueError):
    """A recording lacks a required role; the message lists what was found and what was expected."""


def available_profiles() -> list[str]:
    return sorted(p.stem for p in (schemas_dir() / "profiles").glob("*.json"))


def check_profile(doc, source: str, near: Path | None = None) -> None:
    """Raise ValueError in one line naming ``source``, the key and what was expected, unless ``doc``
    fits ``schemas/profile.schema.json`` and names a known layout (built in, or ``ID.json`` in ``near``,
    the profile file's folder)."""
    errors = sorted(validator("profile.schema.json").iter_errors(doc), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if errors:
        e = errors[0]
        where = "/".join(map(str, e.absolute_path)) or "(top level)"
        more = f" (and {len(errors) - 1} more problem{'s' * (len(errors) > 2)})" if len(errors) > 1 else ""
        what = (f"{e.instance!r} is not a topic name: {TOPIC_RULE}"
                if e.validator == "pattern" and list(e.absolute_path)[-1:] == ["topic"] else e.message)
        raise ValueError(f"{source}: {where}: {what}{more}; see docs/profiles.md")
    layouts = {p.stem for p in (schemas_dir() / "layouts").glob("*.json")}
    name = doc.get("layout", "glove20")
    if name not in layouts and not (near is not None and (Path(near) / f"{name}.json").is_file()):
        raise ValueError(f"{source}: layout: unknown layout {name!r}; known: {', '.join(sorted(layouts))}, or a layout "
                         f"file {name}.json next to the profile")


def _from_doc(doc: dict, source: str = "profile", near: Path | None = None) -> Profile:
    check_profile(doc, source, near)
    roles = {
        name: Role(name, bool(r.get("required", False)), r["topic"], tuple(r["types"]), r.get("hints", ""),
                   bool(r.get("hinted_only", extra_camera(name) is not None)), tuple(r.get("fields", ())))
        for name, r in doc["roles"].items()
    }
    if "camera" not in roles and doc.get("layout", "glove20") == "none":
        raise ValueError(f"{source}: roles: no camera and layout none: such a profile stores nothing (a profile "
                         "without a camera has touch or force: a tactile role and a layout)")
    return Profile(doc["name"], int(doc.get("ros_version", 2)), roles, dict(doc.get("segmentation_labels", {})),
                   str(doc.get("layout", "glove20")), doc.get("frame_rate"))


@functools.cache
def load_profile(name_or_path: str = "glove-ros2") -> Profile:
    """A profile by name (``glove-ros2``) or from a JSON file of the same shape."""
    path = Path(name_or_path)
    if path.suffix == ".json" and path.exists():
        try:
            text = path.read_text(encoding="utf-8")
            if not text.strip():  # `vtdata profile init REC > FILE` that could not draft leaves FILE empty
                raise ValueError(f"{path}: the file is empty, not a profile; make one with `vtdata profile init "
                                 f"RECORDING > {path}` (where it cannot draft one it leaves the file empty and says why)")
            doc = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not JSON ({exc}); a profile is a JSON object (docs/profiles.md)") from None
        return _from_doc(doc, str(path), path.parent)
    if name_or_path not in available_profiles():
        raise KeyError(f"unknown profile {name_or_path!r}; known: {', '.join(available_profiles())} (or a .json file)")
    return _from_doc(load_json("profiles", f"{name_or_path}.json"), f"schemas/profiles/{name_or_path}.json")


def detect(topics: dict[str, str], profile: Profile | None = None, source: str = "recording") -> dict[str, str]:
    """Map roles to topics. ``topics`` is ``{topic: msgtype}``. Returns ``{role: topic}``.

    A role takes the profile's topic when present with an accepted type; otherwise the one topic of an
    accepted type not already taken, using the role's name hints to break ties.
    """
    # readers report types in ROS2 form, so a mismatch is best explained against the ROS2 profile; profiles of
    # stores without touch (layout none) are never guessed: a glove recording must not lose its tactile
    profiles = [profile] if profile else sorted((p for p in map(load_profile, available_profiles()) if p.layout != "none"),
                                                key=lambda p: -p.ros_version)
    errors = []
    for prof in profiles:
        try:
            return _match(topics, prof, source)
        except ProfileMismatch as exc:
            errors.append(exc)
    raise errors[0]


def other_spelling(role: Role, topics: dict[str, str]) -> str | None:
    """The recording's topic of an accepted type that is the role's topic with the leading '/' added or
    removed (``a/b`` for ``/a/b``), when the role's topic itself is not there. ROS1 resolves a relative name
    against its node's namespace, so the two are never taken for the same topic; this only lets a refusal
    or a warning say so."""
    if role.topic in topics:
        return None
    other = role.topic[1:] if role.topic.startswith("/") else "/" + role.topic
    return other if other in topics and role.accepts(topics[other]) else None


def _spelling_note(role: Role, other: str) -> str:
    return (f"the profile's {role.name} topic {role.topic!r} is not in the recording, but {other!r} is (a relative "
            "ROS name is resolved against its node's namespace, so the two are not taken for the same topic: "
            "write the recording's spelling in the profile)")


def spelling_warnings(topics: dict[str, str], profile: Profile, roles: dict[str, str]) -> list[str]:
    """One line per role of ``profile`` whose topic the recording spells with or without the leading '/'
    instead: the role took that topic by its type alone, or was left out (``roles`` is :func:`detect`'s)."""
    out = []
    for role in profile.roles.values():
        other = other_spelling(role, topics)
        if other is None:
            continue
        got = roles.get(role.name)
        what = (f"took {got!r} by its type" if got == other else
                f"took {got!r} instead" if got else "left out")
        out.append(f"role {role.name}: {what}: {_spelling_note(role, other)}")
    return out


def _match(topics: dict[str, str], profile: Profile, source: str) -> dict[str, str]:
    chosen: dict[str, str] = {}
    exact = {r.name: r.topic for r in profile.roles.values() if r.topic in topics and r.accepts(topics[r.topic])}
    chosen.update(exact)
    for role in profile.roles.values():
        if role.name in chosen:
            continue
        taken = set(chosen.values()) | set(exact.values())
        candidates = [t for t, ty in topics.items() if role.accepts(ty) and t not in taken]
        if role.hinted_only:
            candidates = [t for t in candidates if role.hints and re.search(role.hints, t, re.I)]
        else:  # a topic named for a hinted-only role is its, not this role's (/robot/joint_command)
            candidates = [t for t in candidates if not _named_for_hinted_only(t, topics[t], role, profile)]
        if len(candidates) > 1:
            candidates = _prefer_hinted(role, candidates, topics, profile) or candidates
        if len(candidates) == 1:
            chosen[role.name] = candidates[0]
        elif len(candidates) > 1 and role.required:
            other = other_spelling(role, topics)
            raise ProfileMismatch(
                f"{source}: role {role.name!r} is ambiguous between topics {candidates} "
                f"(profile {profile.name!r} expects {role.topic!r}); pass --profile FILE to choose"
                + (f"; {_spelling_note(role, other)}" if other else "")
            )
    missing = [r for r in profile.roles.values() if r.required and r.name not in chosen]
    if missing:
        found = ", ".join(f"{t} [{ty}]" for t, ty in sorted(topics.items())) or "no topics at all"
        wanted = "; ".join(f"{r.name}: a topic of type {' or '.join(r.types)} (e.g. {r.topic})" for r in missing)
        hint = (" A recording without touch: --profile camera-ros2 (a store of layout none)."
                if [r.name for r in missing] == ["tactile"] and profile.layout != "none" else "")
        notes = "".join(f" Note: {_spelling_note(r, o)}." for r in missing if (o := other_spelling(r, topics)))
        raise ProfileMismatch(f"{source}: no topic for required role(s) {wanted}. Found: {found}.{hint}{notes}")
    return chosen


def _named_for_hinted_only(topic: str, msgtype: str, role: Role, profile: Profile) -> bool:
    return any(o.hinted_only and o.name != role.name and o.accepts(msgtype) and o.hints and re.search(o.hints, topic, re.I)
               for o in profile.roles.values())


def _prefer_hinted(role: Role, candidates: list[str], topics: dict[str, str], profile: Profile) -> list[str]:
    """Candidates whose name matches this role's hints and no rival role's (camera vs segmentation)."""
    rivals = [o for o in profile.roles.values() if o.name != role.name and o.hints]

    def belongs_elsewhere(topic: str) -> bool:
        return any(o.accepts(topics[topic]) and re.search(o.hints, topic, re.I) for o in rivals)

    if not role.hints:
        return []
    return [t for t in candidates if re.search(role.hints, t, re.I) and not belongs_elsewhere(t)]
