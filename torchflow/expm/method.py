"""The method protocol of ``expm_multiply``: what a method takes, returns and declares.

A method solves a validated :class:`~.problem.Problem`::

    solve(problem, tol, **options) -> (result, info)

* ``problem.operator`` is A as a counting :class:`~.linear_operator.Operator`, ``problem.B``
  is (n, k), and ``problem.sweeps`` are the grid's times on each side of 0, outward;
* ``result`` is (len(t), n, k), written into ``problem.new_result()`` (the caller's
  ``out`` when one was given); ``info`` is an :class:`~.info.ExpmInfo`;
* ``tol`` is the relative tolerance of :func:`~torchflow.expm.expm_multiply`.

Every method can take the solver's adjoint (the same grid problem on Aᵀ, solved by the
same method, with ∂A by quadrature). A method that can also *record its steps*
declares a ``trajectory`` factory: its ``solve`` then accepts ``observer=`` (an object
with ``step`` and ``keeps``, see :class:`~.trajectory.Trajectory`), and the adjoint
integrates ∂A exactly on the recorded steps instead of by quadrature.
"""
from dataclasses import dataclass
from typing import Callable, Optional


@dataclass(frozen=True)
class Method:
    """A registered method of :data:`torchflow.expm.METHODS`.

    Attributes
    ----------
    name : str
        The registry key (``ExpmInfo.method`` of its results).
    solve : callable
        ``solve(problem, tol, **options) -> (result (len(t), n, k), ExpmInfo)``.
    trajectory : callable, optional
        A factory of step recorders, for methods whose ``solve`` accepts ``observer=``;
        None for methods that record nothing.
    """

    name: str
    solve: Callable
    trajectory: Optional[Callable] = None

    @property
    def records_steps(self) -> bool:
        return self.trajectory is not None
