"""The two-state Gilbert-Elliott packet-loss channel of section 6.1.

A hidden Markov chain with a *good* state (0) and a *bad* state (1):

* ``p`` = P(good -> bad), ``r`` = P(bad -> good) per packet;
* a packet sent in the good state is delivered with probability ``k`` (lost
  with ``1 - k``), in the bad state delivered with ``h`` (lost with ``1 - h``).

``k = 1, h = 0`` is the simple Gilbert model (every loss is a bad-state visit).
Parameters follow Linux netem's ``loss gemodel p r 1-h 1-k``, given there in
percent, and the packet order follows the kernel's ``loss_gilb_ell``: for every
packet the state first makes its transition, then the loss is drawn in the new
state.  netem starts in the good state, so its *first packet* is in the bad
state with probability ``p``: pass ``initial=channel.netem_initial`` to get the
same law for a fresh qdisc; the default everywhere here is the stationary
distribution, as for a block cut from the middle of a long transmission.

All sampling goes through a caller's ``numpy.random.Generator``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from sgi.errors import ChannelError

_NETEM_PERCENT = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)%?"
_NETEM_RE = re.compile(r"^\s*(?:loss\s+)?gemodel((?:\s+" + _NETEM_PERCENT + r"){1,4})\s*$")


@dataclass(frozen=True)
class GilbertElliott:
    """A Gilbert-Elliott channel; all four parameters are probabilities in [0, 1].

    Attributes
    ----------
    p : float
        P(good -> bad) per packet.
    r : float
        P(bad -> good) per packet.
    k : float
        P(delivered | good).  Loss probability in the good state is ``1 - k``.
    h : float
        P(delivered | bad).  Loss probability in the bad state is ``1 - h``.
    """

    p: float
    r: float
    k: float = 1.0
    h: float = 0.0

    def __post_init__(self) -> None:
        for name in ("p", "r", "k", "h"):
            value = getattr(self, name)
            if not (isinstance(value, int | float | np.floating) and 0.0 <= value <= 1.0):
                raise ChannelError(f"Gilbert-Elliott {name} must be in [0, 1], got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.p + self.r == 0.0:
            raise ChannelError("p = r = 0: the chain never changes state, no stationary law")

    # ------------------------------------------------------------ constructors

    @classmethod
    def from_loss_and_burst(
        cls, loss_rate: float, mean_burst: float, h: float = 0.0
    ) -> GilbertElliott:
        """The channel with ``k = 1`` and the given stationary loss rate and mean burst.

        With no loss in the good state, a loss run continues while the next packet
        is lost, which happens with probability ``(1 - r)(1 - h)``, so
        ``mean_burst = 1 / (1 - (1 - r)(1 - h))`` and
        ``loss_rate = pi_bad (1 - h)`` with ``pi_bad = p / (p + r)``.  Solving:
        ``r = 1 - (1 - 1/mean_burst) / (1 - h)``, ``pi_bad = loss_rate / (1 - h)``,
        ``p = r pi_bad / (1 - pi_bad)``.  With ``h = 0`` (simple Gilbert) this is
        ``r = 1 / mean_burst``, ``p = r loss_rate / (1 - loss_rate)``.

        Raises
        ------
        ChannelError
            If no such channel exists: ``mean_burst < 1``, ``h > 1/mean_burst``,
            ``loss_rate >= 1 - h``, or the required ``p`` exceeds 1.
        """
        if not 0.0 <= h < 1.0:
            raise ChannelError(f"h must be in [0, 1), got {h}")
        if not 0.0 <= loss_rate < 1.0 - h:
            raise ChannelError(f"loss rate {loss_rate} not in [0, 1 - h) = [0, {1.0 - h})")
        if not mean_burst >= 1.0:
            raise ChannelError(f"mean burst length {mean_burst} is below 1 packet")
        r = 1.0 - (1.0 - 1.0 / mean_burst) / (1.0 - h)
        if r <= 0.0:
            raise ChannelError(
                f"with loss probability {1.0 - h} in the bad state, the mean burst is "
                f"at most {1.0 / h if h else float('inf')}, not {mean_burst}"
            )
        r = min(r, 1.0)
        pi_bad = loss_rate / (1.0 - h)
        p = r * pi_bad / (1.0 - pi_bad)
        if p > 1.0:
            raise ChannelError(
                f"loss rate {loss_rate} with mean burst {mean_burst} needs p = {p:.4g} > 1"
            )
        return cls(p=p, r=r, k=1.0, h=h)

    @classmethod
    def from_netem(
        cls,
        p_percent: float,
        r_percent: float | None = None,
        one_minus_h_percent: float = 100.0,
        one_minus_k_percent: float = 0.0,
    ) -> GilbertElliott:
        """From netem's ``loss gemodel p [r [1-h [1-k]]]``, all in percent.

        Defaults are iproute2's: ``r = 100 - p``, ``1-h = 100`` (everything in
        the bad state is lost), ``1-k = 0`` (nothing in the good state is).
        (iproute2 before 2019 defaulted ``r`` to 100 instead.)
        """
        if r_percent is None:
            r_percent = 100.0 - p_percent
        return cls(
            p=p_percent / 100.0,
            r=r_percent / 100.0,
            k=1.0 - one_minus_k_percent / 100.0,
            h=1.0 - one_minus_h_percent / 100.0,
        )

    @classmethod
    def parse_netem(cls, text: str) -> GilbertElliott:
        """Parse ``"loss gemodel 1% 10% 70% 0.1%"`` (the ``loss`` and ``%`` are optional)."""
        match = _NETEM_RE.match(text)
        if match is None:
            raise ChannelError(f"not a netem gemodel loss specification: {text!r}")
        values = [float(v.rstrip("%")) for v in match.group(1).split()]
        return cls.from_netem(*values)

    def netem_args(self) -> tuple[float, float, float, float]:
        """``(p, r, 1-h, 1-k)`` in percent, netem's order."""
        return (100.0 * self.p, 100.0 * self.r, 100.0 * (1.0 - self.h), 100.0 * (1.0 - self.k))

    def netem(self) -> str:
        """The ``tc qdisc ... netem`` loss clause, e.g. ``"loss gemodel 12.5% 50% 100% 0%"``."""
        return "loss gemodel " + " ".join(f"{v:.12g}%" for v in self.netem_args())

    # ------------------------------------------------------------ closed forms

    @property
    def transition_matrix(self) -> np.ndarray:
        """``T[s, s']`` = P(next state s' | state s); ``(2, 2) float64``, rows sum to 1."""
        return np.array([[1.0 - self.p, self.p], [self.r, 1.0 - self.r]])

    @property
    def loss_probabilities(self) -> np.ndarray:
        """P(lost | state) as ``(2,) float64``: ``[1 - k, 1 - h]``."""
        return np.array([1.0 - self.k, 1.0 - self.h])

    @property
    def stationary(self) -> np.ndarray:
        """Stationary state law ``[r, p] / (p + r)``, ``(2,) float64``."""
        return np.array([self.r, self.p]) / (self.p + self.r)

    @property
    def netem_initial(self) -> np.ndarray:
        """State law of netem's first packet: start good, then one transition."""
        return np.array([1.0 - self.p, self.p])

    @property
    def loss_rate(self) -> float:
        """Stationary P(a packet is lost) = ``(r (1 - k) + p (1 - h)) / (p + r)``."""
        return float(self.stationary @ self.loss_probabilities)

    def _pair_loss(self) -> float:
        """Stationary P(two consecutive packets are both lost)."""
        ell = self.loss_probabilities
        return float(self.stationary * ell @ self.transition_matrix @ ell)

    @property
    def mean_burst_length(self) -> float:
        """Mean length, in packets, of a run of consecutive losses.

        A *burst* is a maximal run of consecutive lost packets in the stationary
        loss sequence (not a bad-state sojourn: bad-state packets may be
        delivered, good-state ones lost).  By ergodicity the mean run length is
        the loss rate over the rate at which runs start, and a run starts at a
        packet that is lost after one that was not:

            B = P(L_t) / P(not L_{t-1}, L_t) = P(L) / (P(L) - P(L_{t-1}, L_t)),

        where ``P(L_{t-1}, L_t) = sum_{s,s'} pi_s l_s T[s, s'] l_s'`` with
        ``l = [1 - k, 1 - h]``.  For the simple Gilbert model (``k = 1, h = 0``)
        this is ``1 / r``; with ``k = 1`` it is ``1 / (1 - (1 - r)(1 - h))``.
        The tests check it against the independent run-length sum
        ``v (I - T diag(l))^-1 1 / (v 1)``, ``v = pi diag(1 - l) T diag(l)``, and
        against sampled runs.

        Returns 0.0 for a channel that never loses and inf for one that always does.
        """
        loss = self.loss_rate
        if loss == 0.0:
            return 0.0
        starts = loss - self._pair_loss()
        if starts <= 0.0:
            return float("inf")
        return loss / starts

    # ------------------------------------------------------------ block statistics

    def _initial(self, initial: np.ndarray | None) -> np.ndarray:
        if initial is None:
            return self.stationary
        law = np.asarray(initial, dtype=np.float64)
        if law.shape != (2,) or np.any(law < 0) or not np.isclose(law.sum(), 1.0):
            raise ChannelError(f"initial state law must be 2 probabilities, got {initial!r}")
        return law

    def loss_pmf(self, n: int, initial: np.ndarray | None = None) -> np.ndarray:
        """Exact law of the number of lost packets among ``n`` consecutive ones.

        The paper's ``p(m, n)``.  Forward recursion over the states: with
        ``f_t[s, m]`` = P(packet t in state s and m losses among packets 1..t),
        ``g = T^T f_t`` moves to packet t + 1, and
        ``f_{t+1}[s, m] = g[s, m] (1 - l_s) + g[s, m - 1] l_s``.
        ``O(n^2)`` work, vectorized over ``m`` and the states.

        Parameters
        ----------
        n : int
            Packets in the block, ``n >= 0``.
        initial : (2,) float64, optional
            State law of the first packet; the stationary law if omitted.

        Returns
        -------
        (n + 1,) float64
            ``pmf[m]`` = P(m of the n packets are lost); sums to 1.
        """
        if n < 0:
            raise ChannelError(f"block length must be non-negative, got {n}")
        ell = self.loss_probabilities
        keep = 1.0 - ell
        t_transposed = self.transition_matrix.T
        f = np.zeros((2, n + 1))
        f[:, 0] = self._initial(initial)
        if n == 0:
            return f.sum(axis=0)
        g = f
        for _ in range(n):
            f = g * keep[:, None]
            f[:, 1:] += g[:, :-1] * ell[:, None]
            g = t_transposed @ f
        return f.sum(axis=0)

    def sample_losses(
        self,
        rng: np.random.Generator,
        n: int,
        blocks: int = 1,
        initial: np.ndarray | None = None,
    ) -> np.ndarray:
        """Independent loss patterns of ``blocks`` blocks of ``n`` consecutive packets.

        Each block starts from ``initial`` (stationary by default), so the
        blocks are i.i.d. draws of the process ``loss_pmf`` describes.  The loop
        runs over the ``n`` packet positions; every step is vectorized over blocks.

        Parameters
        ----------
        rng : numpy.random.Generator
        n : int
            Packets per block.
        blocks : int
            Number of blocks.
        initial : (2,) float64, optional
            State law of each block's first packet.

        Returns
        -------
        (blocks, n) bool
            True where the packet is lost.
        """
        if n < 0 or blocks < 0:
            raise ChannelError(f"cannot sample {blocks} blocks of {n} packets")
        law = self._initial(initial)
        bad = rng.random(blocks) < law[1]
        move = rng.random((blocks, max(n - 1, 0)))
        draw = rng.random((blocks, n))
        lost = np.empty((blocks, n), dtype=bool)
        loss_good, loss_bad = 1.0 - self.k, 1.0 - self.h
        for t in range(n):
            if t:
                u = move[:, t - 1]
                bad = np.where(bad, u >= self.r, u < self.p)
            lost[:, t] = draw[:, t] < np.where(bad, loss_bad, loss_good)
        return lost
