"""The farm's Lua scripts: each is one atomic step on the server.

Every script names its KEYS and ARGV in the comment above it; :class:`FarmQueue`
registers them once per client. A script that derives one key from another gets the
key layout from :mod:`.keys`, written into its source as constants
(:func:`_with_key_templates`), so the layout is still defined once.
"""

from rayfarm.queue.keys import DRAINED_S, attempts_key, job_key, tiles_stream

_ID = "\x00id\x00"  # a stand-in job id, to split a key builder's output around the id


def _around_id(builder) -> tuple:
    """(text before, text after) the job id in ``builder(job_id)``, as Lua string literals."""
    head, tail = builder(_ID).split(_ID)
    for part in (head, tail):
        if not all(c.isalnum() or c in ":-_." for c in part):
            raise ValueError(f"key text {part!r} needs quoting in Lua")
    return f"'{head}'", f"'{tail}'"


def _with_key_templates(body: str) -> str:
    """``body`` after Lua constants for deriving a job's keys from its tiles stream
    (STREAM_HEAD/TAIL, JOB_HEAD, ATTEMPTS_HEAD/TAIL), DRAINED_MS (the life of
    :func:`drained_streams_key`) and CHUNK (the most keys given to one call)."""
    stream, job, attempts = (_around_id(b) for b in (tiles_stream, job_key, attempts_key))
    if job[1] != "''":
        raise ValueError("job_key must end with the job id")
    lines = [
        f"local STREAM_HEAD, STREAM_TAIL = {stream[0]}, {stream[1]}",
        f"local JOB_HEAD = {job[0]}",
        f"local ATTEMPTS_HEAD, ATTEMPTS_TAIL = {attempts[0]}, {attempts[1]}",
        f"local DRAINED_MS = {max(1, round(DRAINED_S * 1000))}",
        "local CHUNK = 1000",
    ]
    return "\n".join(lines) + "\n" + body.lstrip("\n")


# Store one finished tile, once. Atomic: acknowledge the entry, refuse results for a
# cancelled job or an already written frame, SET NX the result, count it, and when it
# completes its frame, announce the frame (the set only grows, so this fires once).
# KEYS: result, frame tiles set, written set, job hash, tiles stream, frames stream,
#       stores hash, renders hash
# ARGV: blob, tile id, frame, tiles per frame, entry id, group, rays, seconds, job id
# Returns 1 stored, 2 frame already written, 3 duplicate, 0 job cancelled/gone.
STORE_TILE = """
redis.call('XACK', KEYS[5], ARGV[6], ARGV[5])
redis.call('XDEL', KEYS[5], ARGV[5])
redis.call('HINCRBY', KEYS[8], ARGV[2], 1)
local state = redis.call('HGET', KEYS[4], 'state')
if (not state) or state == 'cancelled' then return 0 end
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
"""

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
# KEYS: the drained set, then each job's tiles stream (the job's hash and attempts hash
#       derive from it, as in keys.py: fine on one Redis, not on a cluster)
# ARGV: group, consumer
# Returns {job number (1-based), entry id, tile JSON, attempts} or nil.
CLAIM_TILE = _with_key_templates("""
local DRAINED = KEYS[1]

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
    return {i - 1, entry[1], tile, attempts}
  end
  if reply == false then  -- nothing undelivered (an error, e.g. no group, adds nothing)
    redis.call('SADD', DRAINED, KEYS[i])
    if redis.call('PTTL', DRAINED) < 0 then redis.call('PEXPIRE', DRAINED, DRAINED_MS) end
  end
  return nil
end

for s = 2, #KEYS, CHUNK do  -- in chunks: Lua's unpack has a limit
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

# Store a scene blob unless an intact copy is already there (so a resubmit repairs a
# corrupt one). The check runs on the server: sha1 of the stored bytes vs the new ones'.
# KEYS: scene key; ARGV: blob, its sha1 hex. Returns 1 if written, 0 if already intact.
PUT_SCENE = """
local cur = redis.call('GET', KEYS[1])
if cur and redis.sha1hex(cur) == ARGV[2] then return 0 end
redis.call('SET', KEYS[1], ARGV[1])
return 1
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
