"""cropnav_msgs is a ROS 2 interface package a ROS user can build: package.xml and
CMakeLists.txt agree with the .msg files the wire interface registers."""

import re
import xml.etree.ElementTree as ET

from cropnav.robot_agent.wire import _types

PKG = _types.MSG_DIR / "cropnav_msgs"
BUILTIN = {"bool", "byte", "char", "float32", "float64", "string", "wstring"} | {
    f"{s}int{n}" for s in ("", "u") for n in (8, 16, 32, 64)
}


def _field_packages() -> set[str]:
    """The packages the .msg files' field types come from (``pkg/Type``)."""
    used = set()
    for path in (PKG / "msg").glob("*.msg"):
        for line in path.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            base = re.sub(r"\[.*\]$", "", line.split()[0])
            if "/" in base:
                used.add(base.split("/")[0])
            else:
                assert base in BUILTIN or base in {p.stem for p in (PKG / "msg").glob("*.msg")}, base
    return used


def test_cmakelists_generates_every_msg_with_its_dependencies():
    cmake = (PKG / "CMakeLists.txt").read_text()
    listed = re.findall(r'"msg/(\w+)\.msg"', cmake)
    assert sorted(listed) == sorted(p.stem for p in (PKG / "msg").glob("*.msg"))
    deps = set(re.search(r"DEPENDENCIES ([\w ]+)\n", cmake).group(1).split())
    assert deps == _field_packages() == {"std_msgs", "geometry_msgs", "ackermann_msgs"}
    for dep in deps:
        assert f"find_package({dep} REQUIRED)" in cmake
    assert "project(cropnav_msgs)" in cmake and "ament_package()" in cmake


def test_package_xml_is_a_rosidl_interface_package():
    root = ET.parse(PKG / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "cropnav_msgs"
    assert {e.text for e in root.findall("buildtool_depend")} == {"ament_cmake", "rosidl_default_generators"}
    assert {e.text for e in root.findall("depend")} == _field_packages()
    assert root.findtext("member_of_group") == "rosidl_interface_packages"
    assert root.find("export").findtext("build_type") == "ament_cmake"
