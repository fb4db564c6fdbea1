from glob import glob

from setuptools import find_packages, setup

PACKAGE = "dlgpd_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={PACKAGE: ["graphs/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/graphs", glob(f"{PACKAGE}/graphs/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="DLGPD developers",
    maintainer_email="dlgpd-dev@example.com",
    description="Graph launcher and the dlgpd CLI",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"dlgpd = {PACKAGE}.cli:main"]},
)
