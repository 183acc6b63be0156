from setuptools import find_packages, setup

# VTK 9.4+ picks EGL or OSMesa at run time, so pyvista renders off-screen without X.
VIZ = ["matplotlib>=3.5", "pyvista>=0.43", "vtk>=9.4"]

setup(
    name="torchflow",
    version="0.1.0",
    description="Functional flowlines of tangent vector fields on triangle meshes, in PyTorch",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    license="MIT",
    packages=find_packages(include=["torchflow", "torchflow.*"]),
    python_requires=">=3.9",
    install_requires=[
        "torch>=2.1",
        "numpy>=1.22",
        "scipy>=1.9",
        "torchdiffeq>=0.2.3",
        "trimesh>=4.0",
        "tqdm>=4.60",
        # trimesh's closest-point queries (distance to the surface) need an R-tree.
        "rtree>=1.0",
        # torchflow.geodesic's default method: the heat method on an intrinsic Delaunay triangulation.
        "potpourri3d>=1.0",
    ],
    extras_require={
        "viz": VIZ,
        # Exact geodesics (torchflow.geodesic method="exact"; the locality experiment's default).
        "exact": ["tvb-gdist>=2.1"],
        "dev": VIZ + ["pytest>=7", "tvb-gdist>=2.1", "hypothesis>=6"],
    },
    entry_points={"console_scripts": ["torchflow=torchflow.cli:entry"]},
)
