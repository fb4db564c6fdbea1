from setuptools import find_packages, setup

PACKAGE = "labeler"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="DLGPD developers",
    maintainer_email="dlgpd-dev@example.com",
    description="Sparse success labels (SOLAR) from a person at a keyboard or a scripted judge",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"labeler = {PACKAGE}.node:main"]},
)
