"""``softsmith up``: the whole distributed system on this machine, one run of the protocol, supervised.

1. starts a Python Zenoh router on ``tcp/127.0.0.1:PORT`` (a free port unless ``--port``) and the services
   as subprocesses - sim, predictor (not for the baseline), controller, recorder (MCAP), viz (Rerun .rrd) -
   each a client of that router (``SOFTSMITH_ZENOH_CONNECT``), with the same ``--config``/``--set``; every
   process's arguments are built in one place, :class:`~deploy.launcher.plan.Plan` (one
   :class:`~deploy.supervision.ServiceSpec` per service; which services, in which order: :mod:`common.dataflow`);
2. waits for every service's liveliness token, then sends ``RunControl("start")``;
3. follows the run from ``tracker/pose`` and ``controller/state`` until the sim reports the last tick
   (``RunControl("stop")``), **supervising** every process meanwhile (:mod:`deploy.supervision`): a service
   that exits is restarted or stops the run, as its ``[supervision.<service>]`` policy says - by default the
   predictor (from its snapshot, ``runs/<id>/predictor.snap``), controller, recorder, viewer and router are
   restarted, and a dead sim, tracker or servos service, or a service that keeps crashing, stops the run
   safely: the controller first, then the servos parked by their watchdog (hold, then the safe pose; at
   most ``supervision.park_timeout_s``), then the rest, with a message naming the service. So does a run
   whose pose stream stalls for ``supervision.stall_timeout_s``. Each event goes on
   ``launcher/supervision`` (the recording and the viewer show it) and to the terminal;
4. waits until the recorder has written everything, queries each service's status, stops the services
   (SIGINT, then SIGKILL after a timeout) and the router - also on Ctrl-C;
5. writes ``runs/<id>/``: ``run.mcap`` (and ``run.<n>.mcap`` from a restarted recorder), ``run.rrd`` (and
   ``run.<n>.rrd``), ``trace.npz`` (rebuilt from the recording), ``metrics.json``, ``services.json`` and
   ``logs/``; prints the same summary as ``softsmith experiment`` (``--json``: the same object, plus
   ``realtime`` counters, ``run``, ``supervision`` and ``run_dir``).

``services.json`` is written as soon as the first process starts and again after every start and exit: one
entry per service with its newest process (name, pid, argv, exit code, log, final status) and every process
it had, its restarts, downtime and outages.

**A run that did not finish says so.** ``metrics.json``'s ``run`` holds ``complete``, the planned ticks,
the ticks measured, the ticks of the run's clock that have no pose (``lost_ticks``: a tracker outage), the
unmeasured ticks (``gaps``: without a pose, a command or a controller state, left out of the errors) and
the ``reason`` when it is not complete: the run was stopped (by a policy or a stall), the sim's stop never
came, the recording does not hold the run (a disk that failed, samples of the trace's streams lost and not
recovered: ``recording``), or the pose stream ended before the run did (the last pose more than the
controller's tracker timeout before the end). The summary line says it too, and ``up`` exits with
:data:`~deploy.launcher.results.EXIT_INCOMPLETE` (3) instead of 0. The errors are those of the ticks measured.
A run's clock tick of a pose is its frame number when the tracker has one (the emulated Aurora numbers its
frames with the arm's ticks) and its tick otherwise.

``--devices pty`` (real time only) runs the emulated-hardware deployment instead: the sim keeps the arm
behind a virtual NDI Aurora and Dynamixel bus on pseudo-terminals (``softsmith sim --devices pty``, paths
in ``runs/<id>/devices.json``, stable links in ``runs/<id>/dev/``), and ``softsmith tracker`` and
``softsmith servos`` run their real drivers on them; the device tables come from ``--devices-config``
(default ``config/emulated.toml``) and the ``--set servos.*`` / ``--set tracker.*`` overrides, which go to
the device services only. The run starts once both drivers report their device open. The tracker
numbers its poses from 0 at the start, so the trace is rebuilt exactly as with the sim on the bus.

``--devices real`` runs on the robot: no sim; the tracker and servos services on the ports the device tables of
``--devices-config`` name (a robot.toml; ``softsmith devices`` writes one for the emulated robot). Before
anything starts, :func:`deploy.device_check.check_devices` checks both ports - missing, busy (another process
holds its lock), the wrong device - and ``up`` exits 2 naming each. The tracker is the run's clock: the run has
started when the tracker took the start, its ticks are counted from the frame of its first pose, and the
launcher sends ``RunControl("stop")`` once the pose of the last tick came.

``--external-reference``: the controller follows ``controller/reference`` and ``softsmith reference`` runs as
one more supervised service (``--reference-trajectory NAME``, default the run's, or ``--reference-csv FILE``);
the run starts once it is alive. The viewer options (``--viewer URL``, ``--serve-viewer`` with ``--web-port``,
``--grpc-port``, ``--bind``) go to the viewer service, and the served web viewer's URL is printed here.

``--secure`` runs the same stack with mutual TLS and the router's access control (:mod:`deploy.security`):
a CA, one certificate per process (CN = its name) and one Zenoh config file per process are made in
``runs/<id>/certs/``; the router listens on ``tls/127.0.0.1:PORT`` with the ACL (each stream may be published
by its own services only), and every service - the launcher's own session too - connects with its own
identity (``SOFTSMITH_ZENOH_CONFIG_FILE``). A lockstep run gives the same trace as the unsecured one.

``--fault-injection`` lets the sim take fault switches on its config queryable (the fault tests: pause the
pose stream, unplug an emulated device for a while).

Configuration: every process of the stack gets the same ``--config`` files and ``--set`` overrides (the run
flags ``--method``, ``--gain``, ``--trajectory``, ``--duration`` among them, as the config keys they stand for:
:mod:`core.run.flags`), and each builds the tables it owns; ``up`` builds every table once before it starts
anything (:func:`~deploy.launcher.arguments.load_stack_config`), so a bad key fails at once, naming itself.

The package, one concept a module: :mod:`~deploy.launcher.arguments` (the command line, checked, and the config
every process builds), :mod:`~deploy.launcher.plan` (every process's arguments), :mod:`~deploy.launcher.watch`
(what the run's ticks show of it), :mod:`~deploy.launcher.session` (the launcher's bus session: bring-up,
following the run, the safe stop, settling), :mod:`~deploy.launcher.results` (trace, completeness,
``metrics.json``, ``services.json``, the summary) and :mod:`~deploy.launcher.command` (:func:`up`: all of it, with
one cleanup).
"""

from deploy.launcher.arguments import (
    PTY_PORT_KEYS,
    add_up_arguments,
    load_stack_config,
    note_replaced_environment,
    refuse_replaced_keys,
    service_tables,
)
from deploy.launcher.command import up
from deploy.launcher.plan import Plan
from deploy.launcher.results import EXIT_INCOMPLETE, message_counts, run_completeness
from deploy.launcher.watch import RunWatch

__all__ = ["up", "add_up_arguments", "load_stack_config", "service_tables", "note_replaced_environment",
           "refuse_replaced_keys", "PTY_PORT_KEYS", "message_counts", "Plan", "RunWatch",
           "run_completeness", "EXIT_INCOMPLETE"]
