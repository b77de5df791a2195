#!/bin/sh
# The room agent's container start-up: read the token (from TRACKQA_AGENT_TOKEN or the
# file TRACKQA_AGENT_TOKEN_FILE) and run `trackqa agent`; its options come from the
# TRACKQA_AGENT_* environment (see docs/agent.md).
set -eu
if [ -z "${TRACKQA_AGENT_TOKEN:-}" ] && [ -n "${TRACKQA_AGENT_TOKEN_FILE:-}" ]; then
    TRACKQA_AGENT_TOKEN="$(cat "$TRACKQA_AGENT_TOKEN_FILE")"
    export TRACKQA_AGENT_TOKEN
fi
exec trackqa agent "$@"
