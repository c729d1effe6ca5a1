//! Latest wins: while a headset's frame is being processed, only its newest
//! arrived frame waits; every frame it displaces, and every frame that arrives
//! older than one already taken, is dropped and counted, never processed
//! late. So the update a headset receives always answers its newest frame.

/// A one-place mailbox ordered by sequence number.
#[derive(Debug)]
pub struct LatestSlot<T> {
    waiting: Option<(u64, T)>,
    /// Sequence of the last item handed out by [`take`](Self::take).
    last_taken: Option<u64>,
    dropped_since_take: u64,
    dropped_total: u64,
}

/// What [`LatestSlot::offer`] did with an item.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    /// It waits; nothing was waiting before.
    Queued,
    /// It waits and displaced the older item with this sequence (dropped).
    Replaced { dropped_sequence: u64 },
    /// It was not newer than the newest item seen (waiting or taken), so it
    /// was dropped.
    Stale { newest_sequence: u64 },
}

impl<T> Default for LatestSlot<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T> LatestSlot<T> {
    pub fn new() -> Self {
        Self {
            waiting: None,
            last_taken: None,
            dropped_since_take: 0,
            dropped_total: 0,
        }
    }

    pub fn offer(&mut self, sequence: u64, item: T) -> Offer {
        let newest = match (&self.waiting, self.last_taken) {
            (Some((waiting, _)), _) => Some(*waiting),
            (None, taken) => taken,
        };
        if let Some(newest_sequence) = newest.filter(|&newest| sequence <= newest) {
            self.drop_one();
            return Offer::Stale { newest_sequence };
        }
        match self.waiting.replace((sequence, item)) {
            Some((dropped_sequence, _)) => {
                self.drop_one();
                Offer::Replaced { dropped_sequence }
            }
            None => Offer::Queued,
        }
    }

    /// The waiting item, with how many items were dropped since the previous
    /// take (what the update answering it reports as `frames_dropped`).
    pub fn take(&mut self) -> Option<Taken<T>> {
        let (sequence, item) = self.waiting.take()?;
        self.last_taken = Some(sequence);
        let dropped_before = std::mem::take(&mut self.dropped_since_take);
        Some(Taken {
            sequence,
            item,
            dropped_before,
        })
    }

    pub fn is_empty(&self) -> bool {
        self.waiting.is_none()
    }

    /// Items dropped over the slot's life.
    pub fn dropped_total(&self) -> u64 {
        self.dropped_total
    }

    fn drop_one(&mut self) {
        self.dropped_since_take += 1;
        self.dropped_total += 1;
    }
}

#[derive(Debug, PartialEq)]
pub struct Taken<T> {
    pub sequence: u64,
    pub item: T,
    /// Items dropped since the previous take.
    pub dropped_before: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latest_frame_wins_when_busy() {
        let mut slot = LatestSlot::new();
        assert_eq!(slot.offer(1, "a"), Offer::Queued);
        assert_eq!(slot.take().map(|t| t.sequence), Some(1));
        // Busy with 1: 2, 3, 4 arrive; only 4 survives.
        assert_eq!(slot.offer(2, "b"), Offer::Queued);
        assert_eq!(
            slot.offer(3, "c"),
            Offer::Replaced {
                dropped_sequence: 2
            }
        );
        assert_eq!(
            slot.offer(4, "d"),
            Offer::Replaced {
                dropped_sequence: 3
            }
        );
        let taken = slot.take().unwrap();
        assert_eq!(
            (taken.sequence, taken.item, taken.dropped_before),
            (4, "d", 2)
        );
        assert!(slot.take().is_none());
        assert_eq!(slot.dropped_total(), 2);
    }

    #[test]
    fn a_frame_older_than_one_taken_is_never_processed_late() {
        let mut slot = LatestSlot::new();
        slot.offer(10, ());
        slot.take();
        assert_eq!(
            slot.offer(9, ()),
            Offer::Stale {
                newest_sequence: 10
            }
        );
        assert_eq!(
            slot.offer(10, ()),
            Offer::Stale {
                newest_sequence: 10
            }
        );
        assert!(slot.is_empty());
        slot.offer(12, ());
        assert_eq!(
            slot.offer(11, ()),
            Offer::Stale {
                newest_sequence: 12
            }
        );
        let taken = slot.take().unwrap();
        assert_eq!((taken.sequence, taken.dropped_before), (12, 3));
    }
}
