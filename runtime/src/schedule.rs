//! Episode scheduling: a queue of tasks handed to free env slots in task order, the tasks in
//! flight per slot, and each task's result recorded exactly once by task id. Tasks in flight
//! on a worker that died go back to the front of the queue, in task order.

use std::collections::{HashMap, VecDeque};

use ipc_schemas::TaskSpec;

/// The queue and the record of a run over a list of tasks.
pub struct Schedule<R> {
    /// Position of each task id in the input list (its order of hand-out).
    order: HashMap<u64, usize>,
    pending: VecDeque<TaskSpec>,
    in_flight: HashMap<u64, TaskSpec>,
    results: HashMap<u64, R>,
    total: usize,
}

impl<R> Schedule<R> {
    /// A schedule over `tasks`; their ids must be distinct.
    pub fn new(tasks: &[TaskSpec]) -> Result<Schedule<R>, String> {
        let mut s = Schedule {
            order: HashMap::with_capacity(tasks.len()),
            pending: VecDeque::with_capacity(tasks.len()),
            in_flight: HashMap::new(),
            results: HashMap::new(),
            total: 0,
        };
        s.extend(tasks)?;
        Ok(s)
    }

    /// Appends tasks to the queue, for a run whose tasks arrive while it goes (a host's
    /// chunks); their ids must be new to the run.
    pub fn extend(&mut self, tasks: &[TaskSpec]) -> Result<(), String> {
        for t in tasks {
            let i = self.order.len();
            if self.order.insert(t.task_id, i).is_some() {
                return Err(format!("task id {} appears twice in the task list", t.task_id));
            }
            self.pending.push_back(*t);
            self.total += 1;
        }
        Ok(())
    }

    /// Every task of the run so far.
    pub fn total(&self) -> usize {
        self.total
    }

    /// The next task to start, now in flight.
    pub fn next_task(&mut self) -> Option<TaskSpec> {
        let t = self.pending.pop_front()?;
        self.in_flight.insert(t.task_id, t);
        Some(t)
    }

    pub fn has_pending(&self) -> bool {
        !self.pending.is_empty()
    }

    /// Records the result of an in-flight task. A task not in flight (already recorded, or
    /// re-queued after its worker died) is an error: results are recorded exactly once.
    pub fn record(&mut self, task_id: u64, result: R) -> Result<(), String> {
        if self.in_flight.remove(&task_id).is_none() {
            return Err(format!("result for task {task_id}, which is not in flight"));
        }
        self.results.insert(task_id, result);
        Ok(())
    }

    /// Puts in-flight tasks back at the front of the queue (their worker died), keeping
    /// the queue in task order.
    pub fn requeue(&mut self, task_ids: &[u64]) {
        let mut back: Vec<TaskSpec> = task_ids.iter().filter_map(|id| self.in_flight.remove(id)).collect();
        back.sort_by_key(|t| self.order[&t.task_id]);
        for t in back.into_iter().rev() {
            self.pending.push_front(t);
        }
    }

    pub fn is_complete(&self) -> bool {
        self.results.len() == self.total
    }

    /// The results in task order (all of them, or those recorded so far).
    pub fn into_results(self) -> Vec<R> {
        let mut r: Vec<(usize, R)> = self.results.into_iter().map(|(id, r)| (self.order[&id], r)).collect();
        r.sort_by_key(|(i, _)| *i);
        r.into_iter().map(|(_, r)| r).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn task(id: u64) -> TaskSpec {
        TaskSpec { task_id: id, ..Default::default() }
    }

    #[test]
    fn requeued_tasks_come_back_in_order_and_results_are_recorded_once() {
        let tasks: Vec<TaskSpec> = [10, 11, 12, 13].map(task).to_vec();
        let mut s = Schedule::<u64>::new(&tasks).unwrap();
        let a = s.next_task().unwrap();
        let b = s.next_task().unwrap();
        let c = s.next_task().unwrap();
        s.record(b.task_id, 1).unwrap();
        assert!(s.record(b.task_id, 1).is_err(), "a second result for one task is refused");
        s.requeue(&[c.task_id, a.task_id]);
        assert_eq!(
            [s.next_task().unwrap().task_id, s.next_task().unwrap().task_id, s.next_task().unwrap().task_id],
            [10, 12, 13]
        );
        assert!(s.record(99, 0).is_err());
        for id in [10, 12, 13] {
            s.record(id, id).unwrap();
        }
        assert!(s.is_complete());
        assert_eq!(s.into_results(), vec![10, 1, 12, 13]);
    }

    #[test]
    fn duplicate_ids_are_refused() {
        assert!(Schedule::<()>::new(&[task(1), task(1)]).is_err());
        let mut s = Schedule::<()>::new(&[task(1)]).unwrap();
        assert!(s.extend(&[task(2), task(1)]).is_err(), "an id of the run so far");
    }

    #[test]
    fn tasks_that_arrive_later_queue_behind_the_others() {
        let mut s = Schedule::<u64>::new(&[task(5)]).unwrap();
        let a = s.next_task().unwrap();
        s.record(a.task_id, 5).unwrap();
        assert!(s.is_complete());
        s.extend(&[task(3), task(4)]).unwrap();
        assert!(!s.is_complete() && s.total() == 3);
        assert_eq!([s.next_task().unwrap().task_id, s.next_task().unwrap().task_id], [3, 4]);
        s.record(3, 3).unwrap();
        s.record(4, 4).unwrap();
        assert_eq!(s.into_results(), vec![5, 3, 4], "in order of arrival");
    }
}
