"""What is computed for one mesh and kept with it: one store per mesh, by name.

Geometry and topology (``mesh.face_areas``, ``mesh.hat_gradients``, ``mesh.edge_topology``
…) are :func:`derived` attributes, kept under their own names; operators, solvers and
eigenpairs under the names of :attr:`MeshCache.ENTRIES`. ``mesh.cache.clear()`` forgets
all of it (the next read recomputes), e.g. to free memory; ``mesh.cache.names()`` says
what is held. The Krylov solver's reusable buffers are not a mesh's: they are in
:mod:`torchflow.expm.workspace` (``torchflow.expm.release_workspace()``).
"""


class MeshCache:
    """The named values kept for one :class:`~torchflow.TriMesh` (see the module docstring).

    A name must be a derived attribute of the mesh or one of :attr:`ENTRIES`, so that a
    misspelt name fails instead of computing twice.
    """

    #: Entries that are not mesh attributes: name → what it holds and who keeps it.
    ENTRIES = {
        "covariant_derivative": "CovariantDerivative.of(mesh): D_v's one-ring CSR pattern and the geometry it reads",
        "stable_derivative": "StableDerivative.of(mesh): the monotone derivation's entry rows and edge vectors",
        "lb_eigenpairs": "fields.laplace_beltrami_eigenpairs: the most eigenpairs solved so far, (values, vectors)",
        "heat_geodesic": "geodesic: the heat methods' solvers (factorisations, intrinsic triangulations), by method",
    }
    _derived_names = set()

    def __init__(self):
        self._values = {}

    def _check(self, name):
        if name not in self.ENTRIES and name not in self._derived_names:
            known = sorted(set(self.ENTRIES) | self._derived_names)
            raise KeyError(f"{name!r} is not a mesh cache entry; known entries: {', '.join(known)}")

    def get(self, name, build):
        """The value kept under ``name``, made by ``build()`` (and kept) on first use."""
        try:
            return self._values[name]
        except KeyError:
            self._check(name)
        value = self._values[name] = build()
        return value

    def peek(self, name):
        """The value kept under ``name``, or None if nothing is kept (nothing is built)."""
        self._check(name)
        return self._values.get(name)

    def put(self, name, value):
        """Keep ``value`` under ``name`` (replacing what was kept)."""
        self._check(name)
        self._values[name] = value

    def names(self):
        """The names that hold a value now, sorted."""
        return sorted(self._values)

    def __contains__(self, name):
        return name in self._values

    def clear(self, name=None):
        """Forget every kept value, or the one under ``name``."""
        if name is None:
            self._values.clear()
        else:
            self._check(name)
            self._values.pop(name, None)


class derived:
    """A mesh attribute computed on first read and kept in ``mesh.cache`` under its name.

    Like :func:`functools.cached_property`, but the value lives in the mesh's one
    :class:`MeshCache`, so ``mesh.cache.clear()`` forgets it too.
    """

    def __init__(self, build):
        self.build = build
        self.name = build.__name__
        self.__doc__ = build.__doc__

    def __set_name__(self, owner, name):
        self.name = name
        MeshCache._derived_names.add(name)

    def __get__(self, mesh, owner=None):
        if mesh is None:
            return self
        try:  # the common case, without a closure per read
            return mesh.cache._values[self.name]
        except KeyError:
            return mesh.cache.get(self.name, lambda: self.build(mesh))
