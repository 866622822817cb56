//! Batches of protocol messages for links between hosts (hdca-remote carries them over Zenoh):
//! the same headers and words the iceoryx2 services carry on one host, several messages to a
//! buffer, so that a round of jobs or results costs one network message.
//!
//! Layout, all little-endian `u64`s: the message count, then per message its header as
//! [`IN_HEADER_WORDS`] or [`OUT_HEADER_WORDS`] words (two `u32` fields share a word, the first
//! in the low half), the payload's word count, and the payload.

use crate::{DecodeError, InHeader, OutHeader};

/// Words of an [`InHeader`] in a batch.
pub const IN_HEADER_WORDS: usize = 7;
/// Words of an [`OutHeader`] in a batch.
pub const OUT_HEADER_WORDS: usize = 8;
/// The most messages one batch may claim: a bound checked before anything is allocated, so a
/// corrupt or hostile count cannot make the receiver reserve memory it does not have.
pub const MAX_BATCH_MESSAGES: usize = 1 << 16;

fn pair(lo: u32, hi: u32) -> u64 {
    lo as u64 | (hi as u64) << 32
}

fn split(w: u64) -> (u32, u32) {
    (w as u32, (w >> 32) as u32)
}

/// A header that travels in batches.
pub trait BatchHeader: Sized + Copy {
    /// Words of the header.
    const WORDS: usize;
    /// The header as words.
    fn to_words(&self) -> Vec<u64>;
    /// The header from [`Self::WORDS`] words.
    fn from_words(w: &[u64]) -> Self;
}

impl BatchHeader for InHeader {
    const WORDS: usize = IN_HEADER_WORDS;
    fn to_words(&self) -> Vec<u64> {
        vec![
            pair(self.protocol, self.kind),
            self.version,
            self.job_id,
            self.iteration,
            pair(self.n_params, self.obs_dim),
            pair(self.n_block, self.n_seeds),
            pair(self.request, self.dense),
        ]
    }
    fn from_words(w: &[u64]) -> Self {
        let (protocol, kind) = split(w[0]);
        let (n_params, obs_dim) = split(w[4]);
        let (n_block, n_seeds) = split(w[5]);
        let (request, dense) = split(w[6]);
        InHeader {
            protocol,
            kind,
            version: w[1],
            job_id: w[2],
            iteration: w[3],
            n_params,
            obs_dim,
            n_block,
            n_seeds,
            request,
            dense,
        }
    }
}

impl BatchHeader for OutHeader {
    const WORDS: usize = OUT_HEADER_WORDS;
    fn to_words(&self) -> Vec<u64> {
        vec![
            pair(self.protocol, self.kind),
            pair(self.worker, self.n_rollouts),
            self.job_id,
            self.iteration,
            self.version,
            pair(self.obs_dim, self.act_dim),
            pair(self.n_params, self.task),
            pair(self.pid, self.sim_warnings),
        ]
    }
    fn from_words(w: &[u64]) -> Self {
        let (protocol, kind) = split(w[0]);
        let (worker, n_rollouts) = split(w[1]);
        let (obs_dim, act_dim) = split(w[5]);
        let (n_params, task) = split(w[6]);
        let (pid, sim_warnings) = split(w[7]);
        OutHeader {
            protocol,
            kind,
            worker,
            n_rollouts,
            job_id: w[2],
            iteration: w[3],
            version: w[4],
            obs_dim,
            act_dim,
            n_params,
            task,
            pid,
            sim_warnings,
        }
    }
}

/// A batch of messages as bytes.
pub fn encode_batch<H: BatchHeader>(messages: &[(H, Vec<u64>)]) -> Vec<u8> {
    let words = 1 + messages.iter().map(|(_, w)| H::WORDS + 1 + w.len()).sum::<usize>();
    let mut out = Vec::with_capacity(8 * words);
    let mut put = |w: u64| out.extend_from_slice(&w.to_le_bytes());
    put(messages.len() as u64);
    for (h, payload) in messages {
        h.to_words().into_iter().for_each(&mut put);
        put(payload.len() as u64);
        payload.iter().copied().for_each(&mut put);
    }
    out
}

/// The bytes of one message in a batch (its header, its length word and its payload).
pub fn message_bytes<H: BatchHeader>(payload_words: usize) -> usize {
    8 * (H::WORDS + 1 + payload_words)
}

/// `messages` as batches of at most `cap` bytes each, in order; a message too large for `cap` on
/// its own is a batch of its own (of `8 + message_bytes` bytes). A receiver that accepts
/// `8 + max(cap, its largest message)` bytes then takes every batch, which is how a link can
/// bound what it receives without knowing how many messages a round holds.
pub fn encode_batches<H: BatchHeader>(messages: &[(H, Vec<u64>)], cap: usize) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let (mut start, mut bytes) = (0, 8);
    for (i, (_, payload)) in messages.iter().enumerate() {
        let m = message_bytes::<H>(payload.len());
        if i > start && bytes + m > cap {
            out.push(encode_batch(&messages[start..i]));
            (start, bytes) = (i, 8);
        }
        bytes += m;
    }
    if start < messages.len() {
        out.push(encode_batch(&messages[start..]));
    }
    out
}

/// The messages of a batch; an error names the first thing that does not add up (a length that
/// is not whole words, a count or payload length past the end).
pub fn decode_batch<H: BatchHeader>(bytes: &[u8]) -> Result<Vec<(H, Vec<u64>)>, DecodeError> {
    if !bytes.len().is_multiple_of(8) || bytes.is_empty() {
        return Err(DecodeError(format!("a batch of {} bytes (not a whole number of words)", bytes.len())));
    }
    let words: Vec<u64> = bytes.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
    let count = words[0] as usize;
    if count > MAX_BATCH_MESSAGES || count > words.len() {
        return Err(DecodeError(format!("a batch claiming {} messages in {} words", words[0], words.len())));
    }
    let mut at = 1;
    let mut out = Vec::with_capacity(count);
    for k in 0..count {
        let Some(head) = words.get(at..at + H::WORDS + 1) else {
            return Err(DecodeError(format!("message {k} of {count}: the batch ends inside its header")));
        };
        let h = H::from_words(&head[..H::WORDS]);
        let len = head[H::WORDS] as usize;
        at += H::WORDS + 1;
        let Some(payload) = words.get(at..).filter(|rest| rest.len() >= len).map(|rest| &rest[..len]) else {
            return Err(DecodeError(format!("message {k} of {count}: a payload of {len} words past the batch's end")));
        };
        out.push((h, payload.to_vec()));
        at += len;
    }
    if at != words.len() {
        return Err(DecodeError(format!("{} words after the batch's {count} messages", words.len() - at)));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_under_a_cap_keep_every_message_in_order() {
        let m = |i: u64, n: usize| (OutHeader { job_id: i, ..Default::default() }, vec![i; n]);
        let msgs: Vec<_> = (0..40).map(|i| m(i, (i as usize * 7) % 30)).chain([m(40, 500), m(41, 1)]).collect();
        let cap = 1024;
        let batches = encode_batches(&msgs, cap);
        let largest = msgs.iter().map(|(_, w)| message_bytes::<OutHeader>(w.len())).max().unwrap();
        let mut back = Vec::new();
        for b in &batches {
            let one = decode_batch::<OutHeader>(b).unwrap();
            // Within the cap, or one message alone that exceeds it.
            assert!(b.len() <= cap || (one.len() == 1 && b.len() == 8 + largest), "{} bytes", b.len());
            back.extend(one);
        }
        assert_eq!(back, msgs);
        assert!(batches.len() > 2);
        assert_eq!(encode_batches::<OutHeader>(&[], cap), Vec::<Vec<u8>>::new());
        assert_eq!(encode_batches(&msgs, usize::MAX), vec![encode_batch(&msgs)]);
    }

    #[test]
    fn batches_round_trip_every_field() {
        let ih = InHeader {
            protocol: 2,
            kind: 7,
            version: u64::MAX,
            job_id: 3,
            iteration: 4,
            n_params: u32::MAX,
            obs_dim: 6,
            n_block: 7,
            n_seeds: 8,
            request: 9,
            dense: 10,
        };
        let msgs = vec![(ih, vec![1, 2, 3]), (InHeader::default(), vec![])];
        assert_eq!(decode_batch::<InHeader>(&encode_batch(&msgs)).unwrap(), msgs);
        let oh = OutHeader {
            protocol: 1,
            kind: 2,
            worker: 3,
            n_rollouts: 4,
            job_id: 5,
            iteration: 6,
            version: 7,
            obs_dim: 8,
            act_dim: 9,
            n_params: 10,
            task: u32::MAX,
            pid: 12,
            sim_warnings: 13,
        };
        let msgs = vec![(oh, vec![u64::MAX; 5])];
        assert_eq!(decode_batch::<OutHeader>(&encode_batch(&msgs)).unwrap(), msgs);
    }

    #[test]
    fn a_damaged_batch_is_an_error_not_a_panic() {
        let good = encode_batch(&[(InHeader::default(), vec![1, 2, 3])]);
        for cut in [0, 3, 8, 16, good.len() - 8] {
            assert!(decode_batch::<InHeader>(&good[..cut]).is_err(), "cut at {cut}");
        }
        let mut huge = good.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode_batch::<InHeader>(&huge).is_err());
        let mut long_payload = good.clone();
        let at = 8 * (1 + IN_HEADER_WORDS);
        long_payload[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode_batch::<InHeader>(&long_payload).unwrap_err().0.contains("past the batch's end"));
        let mut trailing = good;
        trailing.extend_from_slice(&[0; 8]);
        assert!(decode_batch::<InHeader>(&trailing).is_err());
    }
}
