"""ament_python package definition for contact_deform."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "contact_deform"

CONSOLE_SCRIPTS = [
    # ROS executables (ros2 run contact_deform <name>)
    "contact_deform_node = contact_deform.ros.node:main",
    "contact_deform_driver = contact_deform.ros.driver:main",
    # offline commands
    "contact-deform-fem = contact_deform.cli.fem:main",
    "contact-deform-generate = contact_deform.cli.generate:main",
    "contact-deform-train = contact_deform.cli.train:main",
    "contact-deform-eval = contact_deform.cli.eval:main",
    "contact-deform-bench = contact_deform.cli.bench:main",
    "contact-deform-stability = contact_deform.cli.stability:main",
    "contact-deform-replay = contact_deform.ros.replay:main",
    "contact-deform-process = contact_deform.ros.process:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["models/*.pt", "models/*.txt", "models/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    extras_require={"test": ["pytest", "hypothesis"]},
    zip_safe=False,
    maintainer="contact_deform maintainers",
    maintainer_email="maintainers@contact-deform.invalid",
    description="Learned contact-centric deformation for real-time soft objects (ROS 2).",
    license="Apache-2.0",
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
