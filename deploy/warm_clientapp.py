#!/usr/bin/env python3
"""A warm ClientApp process for one SuperNode in Flower's process-isolation mode.

Flower 1.42's own SuperExec (subprocess mode) starts a fresh `flwr-clientapp` process for every message: Python,
flwr, torch and the app are imported again and the client's data is loaded again, each time. Started beside
`flower-supernode --isolation process --port P`, this process does the SuperExec's job itself: it takes the node's
ClientApp tasks from the SuperNode's Runtime API (AcquireTask) and runs each one in this interpreter, with the
same steps as `flwr-clientapp` (pull message + context + FAB, install the FAB, load the ClientApp from it, run it,
push the reply and the context), so imports and what the ClientApp keeps at module level stay warm from one
message to the next.

Isolation: one interpreter serves one run (run id + FAB hash). A task of another run re-executes this process
(`os.execv`, same PID) before it is run, so nothing a ClientApp kept can reach another run or another app version;
a SuperNode is one client, so nothing is shared between clients. The script imports only flwr: the ClientApp
comes from the installed FAB, as in `flwr-clientapp`. It exits when the SuperNode (`--parent-pid`) is gone.

Usage: python deploy/warm_clientapp.py --runtime-api-address 127.0.0.1:P [--parent-pid PID]
                                       [--poll-interval 0.05]
"""

from __future__ import annotations

import argparse
import itertools
import os
import signal
import sys
import time
from logging import DEBUG, ERROR, INFO

from flwr.app import Context, Message
from flwr.app.error import Error
from flwr.cli.install import install_from_fab
from flwr.clientapp.client_app import ClientApp, LoadClientAppError
from flwr.clientapp.utils import get_load_client_app_fn
from flwr.common.constant import ErrorCode, SubStatus
from flwr.common.serde import context_from_proto, fab_from_proto, run_from_proto
from flwr.proto.node_pb2 import Node  # pylint: disable=E0611
from flwr.proto.runtime_pb2 import AcquireTaskRequest, PullAppMessagesRequest, PullTaskInputRequest  # pylint: disable=E0611
from flwr.supercore import log
from flwr.supercore.app_utils import start_parent_process_monitor
from flwr.supercore.constant import TaskType
from flwr.supercore.fab import Fab
from flwr.supercore.heartbeat import HeartbeatSender, make_task_heartbeat_fn_http
from flwr.supercore.inflatable.inflatable_protobuf_utils import (
    make_confirm_message_received_fn_protobuf,
    make_pull_object_fn_protobuf,
)
from flwr.supercore.inflatable.inflatable_utils import pull_and_inflate_object_from_tree
from flwr.supercore.interceptors import RuntimeTokenHttpInterceptor, RuntimeVersionHttpInterceptor
from flwr.supercore.retry import make_simple_http_retry_invoker
from flwr.supercore.run import Run
from flwr.supercore.runtime import RuntimeHttpClient
from flwr.supercore.task_identity import TaskIdentity
from flwr.supernode.runtime.run_clientapp import push_message, push_task_output

PULL_BACKOFF_S = (0.02, 0.25)  # first and longest wait for an object the SuperNode has not received yet


def _client(address: str, token: str | None) -> RuntimeHttpClient:
    """An HTTP client of the SuperNode's Runtime API (loopback, plain HTTP as Flower's own SuperExec uses)."""
    interceptors = [RuntimeVersionHttpInterceptor(component_name="flwr-clientapp" if token else "SuperExec")]
    if token:
        interceptors.append(RuntimeTokenHttpInterceptor(token))
    return RuntimeHttpClient.from_server_address(server_address=address, insecure=True, root_certificates=None,
                                                 interceptors=interceptors,
                                                 retry_invoker=make_simple_http_retry_invoker())


def pull_task_input(client: RuntimeHttpClient) -> tuple[Message, Context, Run, Fab]:
    """Flower's `pull_task_input` (message, context, run, FAB of the task) with a short retry for objects the
    SuperNode is still receiving: it creates the task before it has pulled the message's arrays from the
    SuperLink, and Flower's default backoff (1 s, doubling to 10 s) made a prompt worker wait up to ~16 s."""
    res = client.PullTaskInput(PullTaskInputRequest())
    TaskIdentity.task_id, TaskIdentity.run_id, TaskIdentity.node_id = res.task_id, res.run.run_id, res.context.node_id
    context, run, fab = context_from_proto(res.context), run_from_proto(res.run), fab_from_proto(res.fab)
    pulled = client.PullMessages(PullAppMessagesRequest())
    if not pulled.messages_list:
        raise RuntimeError("No messages received from Runtime API")
    node, tree = Node(node_id=context.node_id), pulled.message_object_trees[0]
    message = pull_and_inflate_object_from_tree(
        tree, make_pull_object_fn_protobuf(client.PullObject, node, context.run_id),
        make_confirm_message_received_fn_protobuf(client.ConfirmMessageReceived, node, context.run_id),
        return_type=Message, initial_backoff=PULL_BACKOFF_S[0], backoff_cap=PULL_BACKOFF_S[1],
        max_tries_per_object=None)
    message.metadata.__dict__["_message_id"] = tree.object_id  # as Flower does: the deflated message lacks it
    return message, context, run, fab


class Worker:
    """Runs the ClientApp tasks of one run in this interpreter; installed FABs and loaded apps are kept."""

    def __init__(self, address: str) -> None:
        self.address = address
        self.apps: dict[str, ClientApp] = {}  # FAB hash -> its ClientApp (installed and loaded once)
        self.load = get_load_client_app_fn(default_app_ref="", app_path=None, multi_app=True)
        self.tasks = 0

    def run_task(self, token: str) -> bool:
        """Run the task behind `token` (the steps of flwr-clientapp); True when the ClientApp completed. Logs the
        seconds of its steps: pull (message, context, FAB), load (install + load the app, first task only), app
        (the ClientApp itself), push (reply and context)."""
        client = _client(self.address, token)
        heartbeat = HeartbeatSender(make_task_heartbeat_fn_http(client))
        heartbeat.start()
        message = reply = context = None
        sub_status, details = SubStatus.FAILED, "ClientApp task failed due to unknown reason"
        t = [time.perf_counter()]
        try:
            message, context, run, fab = pull_task_input(client)
            t.append(time.perf_counter())
            self.tasks += 1
            log(INFO, "[warm-clientapp] pid %d: task %d of this process, run %d, %s message", os.getpid(), self.tasks,
                run.run_id, message.metadata.message_type)
            if fab.hash_str not in self.apps:
                install_from_fab(fab.content, skip_prompt=True)
                self.apps[fab.hash_str] = self.load(run.fab_id, run.fab_version, fab.hash_str)
            t.append(time.perf_counter())
            reply = self.apps[fab.hash_str](message=message, context=context)
            sub_status, details = SubStatus.COMPLETED, ""
        except Exception as ex:  # noqa: BLE001 - the reply carries the error, as in flwr-clientapp
            code = ErrorCode.CLIENT_APP_RAISED_EXCEPTION
            reason = str(type(ex)) + ":<'" + str(ex) + "'>"
            if isinstance(ex, LoadClientAppError):
                code, reason = ErrorCode.LOAD_CLIENT_APP_EXCEPTION, "An exception was raised when attempting to load `ClientApp`"
            log(ERROR, "ClientApp raised an exception", exc_info=ex)
            details = reason
            if message is not None:
                reply = Message(Error(code=code, reason=reason), reply_to=message)
        finally:
            t += [time.perf_counter()] * (4 - len(t))
            try:
                if reply is not None and context is not None:
                    push_message(client, reply, context)
            except Exception as ex:  # noqa: BLE001
                log(ERROR, "Failed to push reply message", exc_info=ex)
            try:  # a failed push ends this task (the server records no reply), not the warm process
                push_task_output(client=client, context=context, sub_status=sub_status, details=details)
            except Exception as ex:  # noqa: BLE001
                log(ERROR, "Failed to push the task's output", exc_info=ex)
            heartbeat.stop()
            client.close()
            t.append(time.perf_counter())
            log(INFO, "[warm-clientapp] task %d took: pull %.2f s, load %.2f s, app %.2f s, push %.2f s", self.tasks,
                *(b - a for a, b in itertools.pairwise(t)))
        return sub_status == SubStatus.COMPLETED


def _reexec(args: argparse.Namespace, token: str, serve: str) -> None:
    """Replace this interpreter by a fresh one that runs `token` first and then serves run `serve`."""
    log(INFO, "[warm-clientapp] new run %s: restarting the interpreter", serve)
    argv = [sys.executable, os.path.abspath(__file__), "--runtime-api-address", args.runtime_api_address,
            "--poll-interval", str(args.poll_interval), "--first-token", token, "--serve", serve]
    if args.parent_pid is not None:
        argv += ["--parent-pid", str(args.parent_pid)]
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, argv)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runtime-api-address", required=True, help="the SuperNode's Runtime API, HOST:PORT")
    parser.add_argument("--parent-pid", type=int, default=None, help="exit when this process (the SuperNode) ends")
    parser.add_argument("--poll-interval", type=float, default=0.05, help="seconds between task polls")
    parser.add_argument("--first-token", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--serve", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not 0.001 <= args.poll_interval <= 60:
        parser.error(f"--poll-interval {args.poll_interval}: must be within 0.001-60 s")
    for sig in (signal.SIGINT, signal.SIGTERM):  # stop at once, mid-task too: the SuperNode is gone or stopping
        signal.signal(sig, lambda *_: os._exit(0))
    if args.parent_pid is not None:
        start_parent_process_monitor(args.parent_pid)
    worker, serving = Worker(args.runtime_api_address), args.serve
    if args.first_token:
        worker.run_task(args.first_token)
    acquire = _client(args.runtime_api_address, None)
    log(DEBUG, "[warm-clientapp] polling %s every %.3f s", args.runtime_api_address, args.poll_interval)
    while True:
        try:
            res = acquire.AcquireTask(AcquireTaskRequest(supported_task_types=[TaskType.CLIENT_APP.value]))
        except Exception as ex:  # noqa: BLE001 - a busy SuperNode; if it is gone, the parent monitor ends us
            log(ERROR, "[warm-clientapp] polling the Runtime API failed (%s); trying again in 1 s", ex)
            time.sleep(1.0)
            continue
        if res.HasField("task") and res.token:
            key = f"{res.task.run_id}:{res.task.fab_hash}"
            if serving is not None and key != serving:
                acquire.close()
                _reexec(args, res.token, key)
            serving = key
            worker.run_task(res.token)
            continue
        time.sleep(args.poll_interval)


if __name__ == "__main__":
    main()
