from setuptools import find_packages, setup

PACKAGE = "gp_dynamics"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    entry_points={"console_scripts": [f"gp_dynamics = {PACKAGE}.node:main"]},
    zip_safe=True,
    maintainer="DLGPD developers",
    maintainer_email="dlgpd-dev@example.com",
    description="GP transition and reward models in latent space, joint training from bags",
    license="Apache-2.0",
)
