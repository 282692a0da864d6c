"""a2si: live camera-to-map localization (A2SI, AAAI 2026) for ROS 2 Jazzy.

One distribution installs the model library (a2si_core), the ROS node (a2si_ros) and the
bag tooling (bags). Built by colcon (ament_python) it yields lib/a2si_ros/register_node;
installed by pip it puts every console script in the environment's bin/.
"""
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "a2si_ros"
HERE = Path(__file__).resolve().parent


def _requirements(name):
    lines = (HERE / name).read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]


setup(
    name=PACKAGE,
    version="0.1.0",
    description="Image-to-point-cloud registration (A2SI) as a ROS 2 localization node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["a2si_core", "a2si_core.*", "a2si_ros", "a2si_ros.*",
                                    "bags", "bags.*"]),
    package_data={"a2si_core": ["weights/*.pt", "weights/*.md"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", [str(p) for p in sorted(Path("config").glob("*"))
                                           if p.is_file()]),
        ("share/" + PACKAGE + "/launch", [str(p) for p in sorted(Path("launch").glob("*.xml"))]),
        ("share/" + PACKAGE + "/rviz", [str(p) for p in sorted(Path("rviz").glob("*.rviz"))]),
    ],
    install_requires=[r for r in _requirements("requirements.txt") if not r.startswith("ros-")],
    extras_require={"test": _requirements("requirements-test.txt"),
                    "ros": [r for r in _requirements("requirements.txt") if r.startswith("ros-")]},
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "register_node = a2si_ros.register_node:main",
            "a2si-prepare = a2si_core.data.prepare:main",
            "a2si-synth = a2si_core.data.synthetic:main",
            "a2si-train = a2si_core.train.train:main",
            "a2si-eval = a2si_core.train.evaluate:main",
            "a2si-bench = a2si_core.bench:main",
            "a2si-bag-convert = bags.convert:main",
            "a2si-bag-eval = bags.evaluate:main",
            "a2si-demo = bags.demo:main",
        ],
    },
)
