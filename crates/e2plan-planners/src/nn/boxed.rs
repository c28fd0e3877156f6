//! [`Boxed`]: a module behind a box, so that a module can hold a planner that is itself one
//! of the [`crate::Planner`] variants (burn implements [`Module`] for `Vec` and `Option`,
//! not for `Box`). The box is transparent: the inner module's parameters keep their names.

use burn::module::{
    Content, Devices, Module, ModuleDisplay, ModuleDisplayDefault, ModuleMapper, ModuleVisitor,
};
use burn::tensor::Device;

/// A boxed module with the inner module's parameters, names and display.
#[derive(Clone, Debug)]
pub struct Boxed<M>(pub Box<M>);

impl<M> Boxed<M> {
    /// Boxes `module`.
    pub fn new(module: M) -> Self {
        Self(Box::new(module))
    }
}

impl<M> std::ops::Deref for Boxed<M> {
    type Target = M;

    fn deref(&self) -> &M {
        &self.0
    }
}

impl<M> std::ops::DerefMut for Boxed<M> {
    fn deref_mut(&mut self) -> &mut M {
        &mut self.0
    }
}

impl<M: Module> Module for Boxed<M> {
    fn collect_devices(&self, devices: Devices) -> Devices {
        self.0.collect_devices(devices)
    }

    fn fork(self, device: &Device) -> Self {
        Self::new(self.0.fork(device))
    }

    fn to_device(self, device: &Device) -> Self {
        Self::new(self.0.to_device(device))
    }

    fn train(self) -> Self {
        Self::new(self.0.train())
    }

    fn valid(&self) -> Self {
        Self::new(self.0.valid())
    }

    fn materialize(self) -> Self {
        Self::new(self.0.materialize())
    }

    fn num_params(&self) -> usize {
        self.0.num_params()
    }

    fn visit<V: ModuleVisitor>(&self, visitor: &mut V) {
        self.0.visit(visitor);
    }

    fn map<Mp: ModuleMapper>(self, mapper: &mut Mp) -> Self {
        Self::new(self.0.map(mapper))
    }
}

impl<M: ModuleDisplay> ModuleDisplayDefault for Boxed<M> {
    fn content(&self, content: Content) -> Option<Content> {
        self.0.content(content)
    }

    fn num_params(&self) -> usize {
        ModuleDisplayDefault::num_params(&*self.0)
    }
}

impl<M: ModuleDisplay> ModuleDisplay for Boxed<M> {}
