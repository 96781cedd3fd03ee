"""Maps the project's four top-level folders into the ``mocapd`` namespace.

Metadata lives in pyproject.toml; only the package list is computed here, because
setuptools cannot express "every subpackage of a remapped folder" declaratively. The
data folders under ``mocapd/data`` and ``mocapd/viewer/static`` are listed as (namespace)
packages so that their files ship as package data of their own package.
"""

from setuptools import find_namespace_packages, find_packages, setup

PACKAGE_ROOTS = {
    "mocapd": "mocapd",
    "mocapd.drivers": "drivers",
    "mocapd.protocol": "protocol",
    "mocapd.simulators": "simulators",
}

packages = []
for name, folder in PACKAGE_ROOTS.items():
    packages.append(name)
    packages += [f"{name}.{sub}" for sub in find_packages(folder)]
packages += [f"mocapd.data.{sub}" for sub in find_namespace_packages("mocapd/data")
             if "__pycache__" not in sub]
# the viewer's page and vendored scripts: folders of files, shipped the same way
packages += ["mocapd.viewer.static"] + [
    f"mocapd.viewer.static.{sub}" for sub in find_namespace_packages("mocapd/viewer/static")
    if "__pycache__" not in sub]

setup(packages=packages, package_dir=PACKAGE_ROOTS)
