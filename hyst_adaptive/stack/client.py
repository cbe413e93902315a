"""A client of the fault injector's services, for ``hyst-adaptive inject | faults`` and tests: the
same calls as ``ros2 param set /fault_injector ...`` (SetParametersAtomically) and ``ros2 service
call /fault_injector/list_faults std_srvs/srv/Trigger`` (docs/node_stack.md, "Fault injection").
A stack in a namespace has its injector there: ``namespace="/rig1"`` calls
``/rig1/fault_injector/...``.
"""
from __future__ import annotations

import itertools
import json
import os

from hyst_adaptive.record import normalize_namespace

__all__ = ["INJECTOR", "PAST_AT", "InjectorClient", "fault_parameters", "link_parameters",
           "inject", "list_faults", "injector_name"]

INJECTOR = "/fault_injector"
#: the words of the injector's refusal of a requested time that has already passed
#: (fault_injector_node ``_refuse_past``); ``inject(..., or_now=True)`` falls back to "now" on it
PAST_AT = "is in the past"
_ids = itertools.count()


class InjectorClient:
    """Service client of the fault injector (one DDS participant for several calls)."""

    def __init__(self, node: str = INJECTOR, timeout: float = 10.0,
                 namespace: str | None = None):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        self.target, self.timeout = injector_name(node, namespace), timeout
        self.ctx = Context()
        rclpy.init(context=self.ctx,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"hyst_adaptive_cli_{os.getpid()}_{next(_ids)}",
                                      context=self.ctx, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._clients = {}

    def _client(self, srv_type, name: str):
        cli = self._clients.get(name)
        if cli is None:
            cli = self._clients[name] = self.node.create_client(srv_type, f"{self.target}/{name}")
        if not cli.wait_for_service(timeout_sec=self.timeout):
            raise TimeoutError(f"no {cli.srv_name} service within {self.timeout:g} s (is the "
                               f"stack running, on ROS_DOMAIN_ID="
                               f"{os.environ.get('ROS_DOMAIN_ID', '0')}?)")
        return cli

    def _call(self, cli, request, resend):
        """Send; if unanswered after 2 s, ``resend()`` decides: None = send again, else result.

        A client that has just discovered a service can lose the first response (the server's
        response writer may not have matched this client's reader yet, a Fast DDS race that
        widens on a loaded machine).
        """
        import time
        end = time.monotonic() + self.timeout
        while True:
            fut = cli.call_async(request)
            self.executor.spin_until_future_complete(
                fut, timeout_sec=max(0.1, min(2.0, end - time.monotonic())))
            if fut.done():
                return fut.result()
            cli.remove_pending_request(fut)
            if time.monotonic() >= end:
                raise TimeoutError(f"{cli.srv_name}: no response within {self.timeout:g} s")
            done = resend()
            if done is not None:
                return done

    def call(self, srv_type, name: str, request):
        """An idempotent call (resent until answered or ``timeout``)."""
        return self._call(self._client(srv_type, name), request, lambda: None)

    def _matches(self, actuator, stuck, rho, repair) -> bool:
        row = self.list_faults()["actuators"][actuator - 1]
        if repair:
            return row["state"] == "normal"
        if stuck is not None:
            return row["state"] == "stuck" and row["u_stuck"] == stuck and \
                row["source"] == "service"
        return row["state"] == "loss" and row["rho"] == rho and row["source"] == "service"

    def inject(self, actuator: int, stuck=None, rho=None, at=None,
               repair=False, or_now: bool = False) -> tuple[bool, str]:
        """One atomic SetParametersAtomically call: (accepted, reason). ``rho`` is the
        effectiveness kept (eq. 4: u = rho v).

        Not idempotent: an unanswered request is resent only if it did not take effect
        (checked with ~/list_faults). ``or_now``: if the injector refuses ``at`` because that
        time has passed, request the fault for now instead; the reason then carries the
        refusal (accepted, "<refusal>")."""
        from rcl_interfaces.msg import SetParametersResult
        from rcl_interfaces.srv import SetParametersAtomically
        req = SetParametersAtomically.Request()
        req.parameters = fault_parameters(actuator, stuck, rho, at, repair)
        cli = self._client(SetParametersAtomically, "set_parameters_atomically")

        def resend():
            if self._matches(actuator, stuck, rho, repair):
                return SetParametersAtomically.Response(
                    result=SetParametersResult(successful=True))
            return None
        resp = self._call(cli, req, resend)
        ok, reason = bool(resp.result.successful), resp.result.reason
        if not ok and or_now and at is not None and PAST_AT in reason:
            ok, again = self.inject(actuator, stuck, rho, None, repair)
            return ok, (reason if ok else again)
        return ok, reason

    def inject_link(self, link: str, drop: float, delay: float, duration=None,
                    at=None, or_now: bool = False) -> tuple[bool, str]:
        """A link fault request (drop = delay = 0 clears the link): (accepted, reason);
        ``or_now`` as for ``inject``."""
        from rcl_interfaces.msg import SetParametersResult
        from rcl_interfaces.srv import SetParametersAtomically
        req = SetParametersAtomically.Request()
        req.parameters = link_parameters(link, drop, delay, duration, at)
        cli = self._client(SetParametersAtomically, "set_parameters_atomically")

        def resend():
            rows = [r for r in self.list_faults().get("links", []) if r["link"] == link]
            if drop == 0 and delay == 0:
                done = not any(r["in_effect"] for r in rows)
            else:
                done = any(r["source"] == "service" and r.get("drop", 1.0 if r.get("outage")
                                                            else 0.0) == drop
                           and r.get("delay", 0.0) == delay for r in rows)
            return (SetParametersAtomically.Response(result=SetParametersResult(successful=True))
                    if done else None)
        resp = self._call(cli, req, resend)
        ok, reason = bool(resp.result.successful), resp.result.reason
        if not ok and or_now and at is not None and PAST_AT in reason:
            ok, again = self.inject_link(link, drop, delay, duration, None)
            return ok, (reason if ok else again)
        return ok, reason

    def list_faults(self) -> dict:
        from std_srvs.srv import Trigger
        return json.loads(self.call(Trigger, "list_faults", Trigger.Request()).message)

    def close(self) -> None:
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def injector_name(node: str = INJECTOR, namespace: str | None = None) -> str:
    """The injector's fully qualified name: ``node`` (``/fault_injector``) under ``namespace``
    (``rig1`` -> ``/rig1/fault_injector``). Raises ValueError for an invalid namespace."""
    ns = normalize_namespace(namespace, "--namespace")
    return ("" if ns == "/" else ns) + "/" + node.lstrip("/")


def fault_parameters(actuator: int, stuck=None, rho=None, at=None, repair=False) -> list:
    """The injector parameters of one request (see FaultInjectorNode)."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue

    def dbl(name, v):
        return Parameter(name=f"actuator_{actuator}.{name}", value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=float(v)))
    if repair:
        return [dbl("rho", 1.0)]
    params = [dbl("stuck", stuck)] if stuck is not None else [dbl("rho", rho)]
    if at is not None:
        params.append(dbl("at", at))
    return params


def link_parameters(link: str, drop: float, delay: float, duration=None, at=None) -> list:
    """The injector parameters of one link request (see FaultInjectorNode)."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue

    def dbl(name, v):
        return Parameter(name=f"{link}.{name}", value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=float(v)))
    params = [dbl("drop", drop), dbl("delay", delay)]
    if duration is not None:
        params.append(dbl("duration", duration))
    if at is not None:
        params.append(dbl("at", at))
    return params


def inject(actuator: int, stuck=None, rho=None, at=None, repair=False, timeout=10.0,
           node=INJECTOR, namespace: str | None = None) -> tuple[bool, str]:
    with InjectorClient(node, timeout, namespace) as c:
        return c.inject(actuator, stuck, rho, at, repair)


def list_faults(timeout=10.0, node=INJECTOR, namespace: str | None = None) -> dict:
    with InjectorClient(node, timeout, namespace) as c:
        return c.list_faults()


