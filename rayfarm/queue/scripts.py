"""The farm's Lua scripts: each is one atomic step on the server.

Every script names its KEYS and ARGV in the comment above it; :class:`FarmQueue`
registers them once per client.
"""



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
# KEYS: per job three keys: job hash, tiles stream, attempts hash
# ARGV: group, consumer
# Returns {job number (1-based), entry id, tile JSON, attempts} or nil.
CLAIM_TILE = """
for i = 1, #KEYS, 3 do
  if redis.call('HGET', KEYS[i], 'state') == 'queued' and redis.call('EXISTS', KEYS[i + 1]) == 1 then
    local reply = redis.pcall('XREADGROUP', 'GROUP', ARGV[1], ARGV[2], 'COUNT', 1, 'STREAMS', KEYS[i + 1], '>')
    if type(reply) == 'table' and reply[1] then
      local entry = reply[1][2][1]
      local fields, tile, id = entry[2], nil, nil
      for j = 1, #fields, 2 do
        if fields[j] == 'tile' then tile = fields[j + 1] elseif fields[j] == 'id' then id = fields[j + 1] end
      end
      local attempts = redis.call('HINCRBY', KEYS[i + 2], id, 1)
      return {(i + 2) / 3, entry[1], tile, attempts}
    end
  end
end
return nil
"""

# Mark a frame written, once: record outputs, drop its tile results, count it.
# KEYS: written set, job hash, outputs hash, frame tiles set, frames stream, claim key
# ARGV: frame, outputs JSON, frames-stream entry id, group, frame seconds, of which writing
#       the files, then tile keys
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
for i = 7, #ARGV do redis.call('DEL', ARGV[i]) end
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
