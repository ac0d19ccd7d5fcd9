"""The farm's Lua scripts: each is one atomic step on the server.

Every script names its KEYS and ARGV in the comment above it; :class:`FarmQueue`
registers them once per client. A script that derives one key from another gets the
key layout from :mod:`.keys`, written into its source as constants
(:func:`_with_key_templates`), so the layout is still defined once.
"""

from rayfarm.queue.keys import (
    DRAINED_S, EVENTS_MAXLEN, EVENTS_TTL_S, attempts_key, events_stream, job_key, tiles_stream
)

_ID = "\x00id\x00"  # a stand-in job id, to split a key builder's output around the id


def _around_id(builder) -> tuple:
    """(text before, text after) the job id in ``builder(job_id)``, as Lua string literals."""
    head, tail = builder(_ID).split(_ID)
    for part in (head, tail):
        if not all(c.isalnum() or c in ":-_." for c in part):
            raise ValueError(f"key text {part!r} needs quoting in Lua")
    return f"'{head}'", f"'{tail}'"


# Append one event to a job's log (:func:`events_stream`), capped and with its TTL
# refreshed. pcall: the log must never fail the claim or store it rides along with (a
# Redis out of memory refuses the XADD; the tile goes on).
_APPEND_EVENT = """
local function append_event(key, ...)
  redis.pcall('XADD', key, 'MAXLEN', '~', EVENTS_MAXLEN, '*', ...)
  redis.pcall('PEXPIRE', key, EVENTS_TTL_MS)
end
"""


def _with_key_templates(body: str) -> str:
    """``body`` after Lua constants for deriving a job's keys from its tiles stream
    (STREAM_HEAD/TAIL, JOB_HEAD, ATTEMPTS_HEAD/TAIL, EVENTS_HEAD/TAIL), DRAINED_MS (the life
    of :func:`drained_streams_key`), CHUNK (the most keys given to one call), the event
    log's cap and TTL, and ``append_event(key, field, value, ...)``."""
    stream, job, attempts, events = (_around_id(b) for b in (tiles_stream, job_key, attempts_key, events_stream))
    if job[1] != "''":
        raise ValueError("job_key must end with the job id")
    lines = [
        f"local STREAM_HEAD, STREAM_TAIL = {stream[0]}, {stream[1]}",
        f"local JOB_HEAD = {job[0]}",
        f"local ATTEMPTS_HEAD, ATTEMPTS_TAIL = {attempts[0]}, {attempts[1]}",
        f"local EVENTS_HEAD, EVENTS_TAIL = {events[0]}, {events[1]}",
        f"local DRAINED_MS = {max(1, round(DRAINED_S * 1000))}",
        f"local EVENTS_MAXLEN = {int(EVENTS_MAXLEN)}",
        f"local EVENTS_TTL_MS = {int(EVENTS_TTL_S * 1000)}",
        "local CHUNK = 1000",
    ]
    return "\n".join(lines) + _APPEND_EVENT + body.lstrip("\n")


# Store one finished tile, once. Atomic: acknowledge the entry, refuse results for a
# cancelled job or an already written frame, SET NX the result, count it, and when it
# completes its frame, announce the frame (the set only grows, so this fires once).
# Then log the render (event ``rendered``, its ``stored`` field the code) unless the
# job's record is gone (a log nobody could read).
# KEYS: result, frame tiles set, written set, job hash, tiles stream, frames stream,
#       stores hash, renders hash, events stream
# ARGV: blob, tile id, frame, tiles per frame, entry id, group, rays, seconds, job id,
#       worker id, attempt
# Returns 1 stored, 2 frame already written, 3 duplicate, 0 job cancelled/gone.
STORE_TILE = _with_key_templates("""
local function store()
  redis.call('XACK', KEYS[5], ARGV[6], ARGV[5])
  redis.call('XDEL', KEYS[5], ARGV[5])
  redis.call('HINCRBY', KEYS[8], ARGV[2], 1)
  local state = redis.call('HGET', KEYS[4], 'state')
  if not state then return nil end
  if state == 'cancelled' then return 0 end
  if redis.call('SISMEMBER', KEYS[3], ARGV[3]) == 1 then return 2 end
  if not redis.call('SET', KEYS[1], ARGV[1], 'NX') then return 3 end
  redis.call('SADD', KEYS[2], ARGV[2])
  redis.call('HINCRBY', KEYS[7], ARGV[2], 1)
  redis.call('HINCRBY', KEYS[4], 'tiles_done', 1)
  redis.call('HINCRBY', KEYS[4], 'rays', ARGV[7])
  redis.call('HINCRBYFLOAT', KEYS[4], 'render_seconds', ARGV[8])
  if redis.call('SCARD', KEYS[2]) == tonumber(ARGV[4]) then
    redis.call('XADD', KEYS[6], '*', 'job', ARGV[9], 'frame', ARGV[3])
  end
  return 1
end

local code = store()
if code == nil then return 0 end  -- the job's record is gone
append_event(KEYS[9], 'event', 'rendered', 'tile', ARGV[2], 'worker', ARGV[10], 'attempt', ARGV[11],
             'seconds', ARGV[8], 'rays', ARGV[7], 'stored', code)
return code
""")

# Take the next tile from the first job, in the order given, that has one, and count
# the start. One round trip whatever the number of jobs; a job not in state "queued"
# (cancelled) is skipped, which is how workers stop at the next tile boundary.
#
# Cost. Probing a job (HGET state, XREADGROUP) is what made a claim slow with many
# active jobs of which most have nothing queued (every tile leased, or waiting on
# assembly). So a probe that finds a queued job with nothing undelivered adds its
# stream to the drained set (:func:`drained_streams_key`), and claims skip drained
# streams: one SMISMEMBER for them all replaces a probe each. The paths that queue
# tiles again (requeue, and so reclaim; resume, retry, re-render) remove the stream in
# the same transaction, so their tiles are taken at once and the priority order stays
# exact; the set also expires DRAINED_MS after its first member, so a path that did
# not would delay its tiles by that much at most, never lose them.
#
# A tile taken leaves the queued-tiles list (the farm's queue depth), sets the job's
# ``started_at`` (its first claim: the start of the ETA's tile rate) and is logged
# (event ``claimed``) in the job's event log.
# KEYS: the drained set, the queued-tiles list, then each job's tiles stream (the job's
#       hash, attempts hash and event log derive from it, as in keys.py: fine on one
#       Redis, not on a cluster)
# ARGV: group, consumer, now (the claimer's clock)
# Returns {job number (1-based), entry id, tile JSON, attempts} or nil.
CLAIM_TILE = _with_key_templates("""
local DRAINED, QUEUED = KEYS[1], KEYS[2]

-- Probe KEYS[i]: take the job's next entry and count the start; or, when the job is
-- queued but every entry was delivered (leased), add the stream to the drained set.
local function take(i)
  local id = string.sub(KEYS[i], #STREAM_HEAD + 1, #KEYS[i] - #STREAM_TAIL)
  if redis.call('HGET', JOB_HEAD .. id, 'state') ~= 'queued' then return nil end
  local reply = redis.pcall('XREADGROUP', 'GROUP', ARGV[1], ARGV[2], 'COUNT', 1, 'STREAMS', KEYS[i], '>')
  if type(reply) == 'table' and reply[1] then
    local entry = reply[1][2][1]
    local fields, tile, tid = entry[2], nil, nil
    for j = 1, #fields, 2 do
      if fields[j] == 'tile' then tile = fields[j + 1] elseif fields[j] == 'id' then tid = fields[j + 1] end
    end
    local attempts = redis.call('HINCRBY', ATTEMPTS_HEAD .. id .. ATTEMPTS_TAIL, tid, 1)
    redis.call('LPOP', QUEUED)
    redis.call('HSETNX', JOB_HEAD .. id, 'started_at', ARGV[3])
    append_event(EVENTS_HEAD .. id .. EVENTS_TAIL, 'event', 'claimed', 'tile', tid, 'worker', ARGV[2],
                 'attempt', attempts)
    return {i - 2, entry[1], tile, attempts}
  end
  if reply == false then  -- nothing undelivered (an error, e.g. no group, adds nothing)
    redis.call('SADD', DRAINED, KEYS[i])
    if redis.call('PTTL', DRAINED) < 0 then redis.call('PEXPIRE', DRAINED, DRAINED_MS) end
  end
  return nil
end

for s = 3, #KEYS, CHUNK do  -- in chunks: Lua's unpack has a limit
  local drained = redis.call('SMISMEMBER', DRAINED, unpack(KEYS, s, math.min(s + CHUNK - 1, #KEYS)))
  for j = 1, #drained do
    if drained[j] == 0 then
      local got = take(s + j - 1)
      if got then return got end
    end
  end
end
return nil
""")

# Mark a frame written, once: record outputs, drop its tile results, count it.
# KEYS: written set, job hash, outputs hash, frame tiles set, frames stream, claim key,
#       frame quality hash
# ARGV: frame, outputs JSON, frames-stream entry id, group, frame seconds, of which writing
#       the files, the frame's error estimate JSON ('' without an error target), then
#       tile keys
# Returns 1 if this call marked it, 0 if it was already written.
MARK_WRITTEN = """
redis.call('XACK', KEYS[5], ARGV[4], ARGV[3])
redis.call('XDEL', KEYS[5], ARGV[3])
redis.call('DEL', KEYS[6])
if redis.call('SADD', KEYS[1], ARGV[1]) == 0 then return 0 end
redis.call('HSET', KEYS[3], ARGV[1], ARGV[2])
redis.call('HINCRBY', KEYS[2], 'frames_done', 1)
redis.call('HINCRBYFLOAT', KEYS[2], 'assemble_seconds', ARGV[5])
redis.call('HINCRBYFLOAT', KEYS[2], 'write_seconds', ARGV[6])
redis.call('DEL', KEYS[4])
if ARGV[7] ~= '' then redis.call('HSET', KEYS[7], ARGV[1], ARGV[7]) end
for i = 8, #ARGV do redis.call('DEL', ARGV[i]) end
return 1
"""

# After a failed scene put (rayfarm.queue.scenes): delete its chunks, unless the scene
# is published (its manifest is there: an intact copy being checked, or another put
# that finished). KEYS: scene key. Returns 1 if deleted.
DROP_UNPUBLISHED_SCENE = """
if redis.call('HEXISTS', KEYS[1], 'meta') == 1 then return 0 end
return redis.call('DEL', KEYS[1])
"""

# Claim a job's output paths, all or none: refuse when another job that is not failed
# already owns one of them (unless overwriting, which takes them over).
# KEYS: outputs index hash, then the job hash of every current owner (resolved in ARGV)
# ARGV: job id, overwrite (0/1), then relative output bases
# Returns {} when claimed, else a flat list {base, owner, ...} of the conflicts.
CLAIM_OUTPUTS = """
local conflicts = {}
if ARGV[2] == '0' then
  for i = 3, #ARGV do
    local owner = redis.call('HGET', KEYS[1], ARGV[i])
    if owner and owner ~= ARGV[1] then
      local state = redis.call('HGET', KEYS[2] .. owner, 'state')
      if state and state ~= 'failed' then
        table.insert(conflicts, ARGV[i])
        table.insert(conflicts, owner)
      end
    end
  end
end
if #conflicts > 0 then return conflicts end
for i = 3, #ARGV do redis.call('HSET', KEYS[1], ARGV[i], ARGV[1]) end
return conflicts
"""

# Move a job from one state to another if the state machine allows it.
# KEYS: job hash; ARGV: new state, allowed-from states...
# Returns 1 on success, 0 if the current state is not one of the allowed ones.
TRANSITION = """
local cur = redis.call('HGET', KEYS[1], 'state')
for i = 2, #ARGV do
  if cur == ARGV[i] then
    redis.call('HSET', KEYS[1], 'state', ARGV[1])
    return 1
  end
end
return 0
"""

# Drop a job's tiles stream (cancelled, failed, or done with stale copies left) and take
# its queued tiles off the queued-tiles list in the same step, so the farm's queue depth
# never counts tiles nobody will take. Queued = entries not delivered: XLEN less the
# group's pending count (acknowledged entries are deleted at once); a stream without
# the group has nothing anyone could take.
# KEYS: tiles stream, queued-tiles list; ARGV: group
# Returns how many queued tiles were dropped.
DROP_TILES = """
local queued = 0
local pending = redis.pcall('XPENDING', KEYS[1], ARGV[1])
if type(pending) == 'table' and pending[1] ~= nil then
  queued = redis.call('XLEN', KEYS[1]) - pending[1]
end
if queued > 0 then redis.call('LTRIM', KEYS[2], queued, -1) end
redis.call('DEL', KEYS[1])
return queued
"""

# Set the queued-tiles list's length to the queued tiles of every job's stream (as in
# DROP_TILES), read in the same step: the repair for whatever changed a stream without
# the list (a client from before the list existed, a Redis restored from an older
# snapshot). Jobs come from the jobs zset; their streams derive from the ids.
# KEYS: jobs zset, queued-tiles list; ARGV: group
# Returns {length before, length after}.
RECOUNT_QUEUED = _with_key_templates("""
local total = 0
for _, id in ipairs(redis.call('ZRANGE', KEYS[1], 0, -1)) do
  local stream = STREAM_HEAD .. id .. STREAM_TAIL
  if redis.call('XLEN', stream) > 0 then
    local pending = redis.pcall('XPENDING', stream, ARGV[1])
    if type(pending) == 'table' and pending[1] ~= nil then
      total = total + redis.call('XLEN', stream) - pending[1]
    end
  end
end
local before = redis.call('LLEN', KEYS[2])
if total < before then redis.call('LTRIM', KEYS[2], before - total, -1) end
local ones = {}
for i = 1, CHUNK do ones[i] = 1 end
local missing = total - before
while missing > 0 do
  local n = math.min(missing, CHUNK)
  redis.call('RPUSH', KEYS[2], unpack(ones, 1, n))
  missing = missing - n
end
return {before, total}
""")
